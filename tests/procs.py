"""Helpers for tests that drive CLI processes (no tests here)."""

import signal


def interruptible() -> None:
    """Popen preexec_fn: let the child take Ctrl-C even when the test run itself was started in
    the background (a non-interactive shell starts background jobs with SIGINT ignored, a child
    inherits that, and Python then never raises KeyboardInterrupt)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
