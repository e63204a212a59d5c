"""Run every benchmark (``bench/bench_*.py``, each a ``main() -> str`` Markdown section) and
write them to ``bench/results.md``. ``python bench/run.py [name ...]`` runs only the named ones
(e.g. ``sim ingest``) and keeps the other sections from their last run (``bench/out/*.md``)."""

from __future__ import annotations

import importlib.util
import platform
import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(names: list[str]) -> int:
    modules = sorted(HERE.glob("bench_*.py"))
    if names:
        modules = [m for m in modules if m.stem.removeprefix("bench_") in names]
    kept = HERE / "out"
    kept.mkdir(exist_ok=True)
    failed = 0
    for path in modules:
        print(f"== {path.stem} ...", flush=True)
        started = time.perf_counter()
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
            section = module.main()
        except Exception:  # noqa: BLE001 - a failed benchmark is reported, the rest still run
            failed += 1
            section = f"## {path.stem}\n\nFAILED:\n\n```\n{traceback.format_exc()}```\n"
        stamp = f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC"
        (kept / f"{path.stem}.md").write_text(f"{section}\n\n(run {stamp})\n")
        print(f"   {time.perf_counter() - started:.0f} s", flush=True)
    sections = [f"# Benchmarks\n\n{platform.processor() or platform.machine()}, Python "
                f"{platform.python_version()}; single-core figures unless stated. Each section "
                f"says when it ran.\n"]
    sections += [p.read_text() for p in sorted(kept.glob("bench_*.md"))]
    out = HERE / "results.md"
    out.write_text("\n\n".join(sections) + "\n")
    print(f"wrote {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
