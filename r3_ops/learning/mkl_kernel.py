"""Matrix products and vector exponentials and logarithms for the compiled training steps
(:mod:`r3_ops.learning.mixture_kernel`, :mod:`r3_ops.learning.autoencoder_kernel`), from the
Intel MKL that torch itself computes with.

numba's ``np.dot`` calls the OpenBLAS that scipy ships; ``torch.mm`` calls Intel MKL, which torch
links into ``libtorch_cpu.so`` and exports there under its Fortran names (``sgemm_``,
``dgemm_``). On the training steps' products (a minibatch of 128 rows by 33-256 columns, one
thread) MKL takes up to a third less time than OpenBLAS and is never slower
(``bench/results.md``, "Models: training and scoring"), and it is the library the benchmark's
matrix-product floor is timed on. MKL's vector math (``vmdExp``, ``vmdLn``: :func:`exp_in_place`,
:func:`log_in_place`) computes a minibatch's exponentials in a third of the time of the scalar
loop over the C library's ``exp`` (measured on 2,560 float64 values, as accurate: within one
unit in the last place). The kernels call them from compiled code: the library is
loaded into LLVM's symbol search (``llvmlite.binding.load_library_permanently``) when this
module is imported, and the symbols are resolved by name, so the callers stay in numba's on-disk
cache. MKL runs as many threads as torch is set to (``torch.set_num_threads``); training sets one.
Imported lazily, with the kernels (numba's import and compilation are paid by training only).
"""

from __future__ import annotations

import os

import numpy as np
import torch
from llvmlite import binding
from numba import njit, types

TORCH_LIBRARY = os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so")
SYMBOLS = ("sgemm_", "dgemm_", "vmdExp", "vmdLn")
"""MKL's routines the kernels call, by the names ``libtorch_cpu.so`` exports them under."""


def require_symbols(names: tuple[str, ...], library: str) -> None:
    """Raise ImportError naming ``library`` and the first of ``names`` that LLVM's symbol search
    cannot find (compiled code calling a missing symbol would crash the process, not raise)."""
    missing = [name for name in names if not binding.address_of_symbol(name)]
    if missing:
        raise ImportError(f"{library}: does not export {', '.join(missing)}; the compiled training "
                          f"steps need torch's MKL build (torch as pinned in pyproject.toml)")


binding.load_library_permanently(TORCH_LIBRARY)
require_symbols(SYMBOLS, TORCH_LIBRARY)

_FORTRAN_GEMM = types.void(*([types.intp] * 13))   # every argument by address (Fortran), LP64 ints
_SGEMM = types.ExternalFunction("sgemm_", _FORTRAN_GEMM)
_DGEMM = types.ExternalFunction("dgemm_", _FORTRAN_GEMM)
_NO_TRANSPOSE, _TRANSPOSE = ord("N"), ord("T")
_VECTOR_MATH = types.void(types.int32, types.intp, types.intp, types.int64)  # n, in, out, mode
_VMD_EXP = types.ExternalFunction("vmdExp", _VECTOR_MATH)
_VMD_LN = types.ExternalFunction("vmdLn", _VECTOR_MATH)
_HIGH_ACCURACY_NO_ERRNO = 0x2 | 0x100
"""``VML_HA | VML_ERRMODE_IGNORE``: MKL's default accuracy, without its default error mode, which
sets ``errno`` on every underflowing result and then takes ten times as long (measured: 2,560
exponentials of values near -1e6, 372 us against 37)."""


@njit(cache=True, error_model="numpy")
def _vector_operand(values: np.ndarray) -> int:
    """The address of ``values``, a contiguous float64 array (anything else raises ValueError)."""
    if values.itemsize != 8 or not values.flags.c_contiguous:
        raise ValueError("MKL vector math: values must be a contiguous float64 array")
    return values.ctypes.data


@njit(cache=True, error_model="numpy")
def exp_in_place(values: np.ndarray) -> None:
    """``values = exp(values)`` for a contiguous float64 array (MKL ``vmdExp``, in place)."""
    address = _vector_operand(values)
    _VMD_EXP(values.size, address, address, _HIGH_ACCURACY_NO_ERRNO)


@njit(cache=True, error_model="numpy")
def log_in_place(values: np.ndarray) -> None:
    """``values = log(values)`` for a contiguous float64 array (MKL ``vmdLn``, in place)."""
    address = _vector_operand(values)
    _VMD_LN(values.size, address, address, _HIGH_ACCURACY_NO_ERRNO)


@njit(cache=True, error_model="numpy")
def _column_major(a: np.ndarray) -> tuple[int, int]:
    """How BLAS (column-major) reads the matrix ``a`` (rows, columns) from its memory: (``N`` or
    ``T``, leading dimension). Rows of unit-stride columns (C order) read as ``a``'s transpose;
    columns of unit-stride rows (Fortran order, a transposed view) as ``a`` itself."""
    rows, columns = a.shape
    if a.strides[1] == a.itemsize or columns == 1:
        return _NO_TRANSPOSE, max(1, a.strides[0] // a.itemsize if rows > 1 else columns)
    if a.strides[0] == a.itemsize or rows == 1:
        return _TRANSPOSE, max(1, a.strides[1] // a.itemsize if columns > 1 else rows)
    raise ValueError("gemm: an operand has no unit stride in either dimension")


@njit(cache=True, error_model="numpy")
def gemm(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """``out = a b`` for float32 or float64 matrices ``a`` (m, k), ``b`` (k, n) and ``out`` (m, n,
    rows of unit-stride columns: C order or a row slice of it). ``a`` and ``b`` may be C-order
    arrays or transposed views of them (``h.T``), as ``np.dot`` takes them; other layouts raise
    ValueError."""
    m, k = a.shape
    n = b.shape[1]
    if b.shape[0] != k or out.shape[0] != m or out.shape[1] != n:
        raise ValueError("gemm: operand shapes do not match")
    if a.itemsize != b.itemsize or a.itemsize != out.itemsize:
        raise ValueError("gemm: operands of different float types")
    if m == 0 or n == 0:
        return
    if k == 0:
        out[:] = 0.0
        return
    if out.strides[1] != out.itemsize and n > 1:
        raise ValueError("gemm: out must have unit-stride columns")
    # row-major out (m x n) is column-major out^T (n x m) = b^T a^T: BLAS multiplies b by a
    transpose_b, ld_b = _column_major(b)
    transpose_a, ld_a = _column_major(a)
    ld_out = max(1, out.strides[0] // out.itemsize if m > 1 else n)
    flags = np.array([transpose_b, transpose_a], dtype=np.uint8)
    sizes = np.array([n, m, k, ld_b, ld_a, ld_out], dtype=np.int32)
    factors = np.array([1.0, 0.0], dtype=a.dtype)            # alpha, beta
    arguments = (flags.ctypes.data, flags[1:].ctypes.data, sizes.ctypes.data,
                 sizes[1:].ctypes.data, sizes[2:].ctypes.data, factors.ctypes.data, b.ctypes.data,
                 sizes[3:].ctypes.data, a.ctypes.data, sizes[4:].ctypes.data,
                 factors[1:].ctypes.data, out.ctypes.data, sizes[5:].ctypes.data)
    if a.itemsize == 4:
        _SGEMM(*arguments)
    else:
        _DGEMM(*arguments)
