"""Ctrl-C during ``import sparsedeform`` (the CLI's start-up).

Some dependencies import their optional parts inside ``try: ... except BaseException``, so a
Ctrl-C that lands there is swallowed and start-up goes on as if nothing happened. While the
package imports, SIGINT is therefore only recorded; once the imports are done the default
handler is back and a recorded Ctrl-C is raised as :class:`KeyboardInterrupt`, reported by
the CLI as one line ("sparsedeform: interrupted") instead of a traceback.
"""

from __future__ import annotations

import signal
import sys
import threading

_pending: list[int] = []
_previous = None


def _record(signum, frame) -> None:
    package = sys.modules.get(__package__)
    if package is None or not getattr(package.__spec__, "_initializing", False):
        # The import failed or finished without delivering: behave as Python normally does.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        raise KeyboardInterrupt
    _pending.append(signum)


def defer_interrupts() -> None:
    """Record SIGINT instead of raising it (main thread, default handler only)."""
    global _previous
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return
    _previous = signal.signal(signal.SIGINT, _record)


def deliver_interrupts() -> None:
    """Restore the handler; raise KeyboardInterrupt if Ctrl-C came while importing."""
    global _previous
    if _previous is None:
        return
    signal.signal(signal.SIGINT, _previous)
    _previous = None
    if _pending:
        _pending.clear()
        previous_hook = sys.excepthook

        def hook(kind, value, tb):
            if issubclass(kind, KeyboardInterrupt):
                print("sparsedeform: interrupted", file=sys.stderr)
            else:
                previous_hook(kind, value, tb)

        sys.excepthook = hook
        raise KeyboardInterrupt
