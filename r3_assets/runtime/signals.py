"""Interrupt dispositions for processes that run Dagster in-process (the ``r3`` command, tests).

A process started in the background of a non-interactive shell (``cmd &`` in a script, cron
wrappers, ``nohup ... &``) inherits SIGINT ignored. Dagster gives SIGTERM SIGINT's disposition
(``dagster._utils.interrupts.setup_interrupt_handlers``), and the ``tail -F`` processes of its
compute-log capture inherit both: they then ignore ``terminate()``, every step waits 30 s for
each of its two tails before giving up, and the tails outlive the run (seen: a release
partition that imports in 4 s took 65 s, eight tails left alive). Nothing reaches a background
job of a non-interactive shell from a terminal, so restoring Python's own handlers loses
nothing.
"""

from __future__ import annotations

import signal


def restore_interrupts() -> None:
    """Python's SIGINT handler and the default SIGTERM action where they are ignored."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
