"""Run every benchmark (``bench/bench_*.py``, each a ``main() -> str`` Markdown section) and
write them to ``bench/results.md``. ``python bench/run.py [name ...]`` runs only the named ones
(e.g. ``sim ingest``); the other sections stay as they are in ``results.md`` (each section sits
under a ``<!-- section: bench_<name> -->`` marker, so the file itself keeps them, in a clean
clone as well)."""

from __future__ import annotations

import importlib.util
import platform
import re
import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results.md"
MARKER = re.compile(r"^<!-- section: (bench_\w+) -->$", re.MULTILINE)


def kept_sections(text: str) -> dict[str, str]:
    """The sections of a ``results.md`` text by benchmark module name (``bench_sim``)."""
    parts = MARKER.split(text)
    return {name: body.strip() for name, body in zip(parts[1::2], parts[2::2])}


def run_section(path: Path) -> tuple[str, bool]:
    """One benchmark module's Markdown section, stamped with the time it ran (a failure is
    reported as the section); and whether it succeeded."""
    print(f"== {path.stem} ...", flush=True)
    started = time.perf_counter()
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    ok = True
    try:
        spec.loader.exec_module(module)
        section = module.main()
    except Exception:  # noqa: BLE001 - a failed benchmark is reported, the rest still run
        ok = False
        section = f"## {path.stem}\n\nFAILED:\n\n```\n{traceback.format_exc()}```\n"
    print(f"   {time.perf_counter() - started:.0f} s", flush=True)
    return f"{section.strip()}\n\n(run {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC)", ok


def main(names: list[str]) -> int:
    modules = sorted(HERE.glob("bench_*.py"))
    unknown = set(names) - {m.stem.removeprefix("bench_") for m in modules}
    if unknown:
        print(f"no benchmark named {', '.join(sorted(unknown))}; there are: "
              f"{', '.join(m.stem.removeprefix('bench_') for m in modules)}", file=sys.stderr)
        return 2
    sections = kept_sections(RESULTS.read_text()) if RESULTS.exists() else {}
    failed = 0
    for path in modules:
        if names and path.stem.removeprefix("bench_") not in names:
            continue
        sections[path.stem], ok = run_section(path)
        failed += not ok
    header = (f"# Benchmarks\n\n{platform.processor() or platform.machine()}, Python "
              f"{platform.python_version()}; single-core figures unless stated. Each section "
              f"says when it ran.\n")
    body = [f"<!-- section: {m.stem} -->\n{sections[m.stem]}" for m in modules
            if m.stem in sections]
    RESULTS.write_text("\n\n".join([header, *body]) + "\n")
    print(f"wrote {RESULTS}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
