"""compose's SIGTERM handler (``kill PID`` stops it as Ctrl-C does) lives only while compose runs:
a caller's own handler is back afterwards (CliRunner, a notebook, a scheduler's wrapper)."""

import signal

import pytest

from ravla import cli


def test_sigterm_raises_keyboardinterrupt_inside_and_the_callers_handler_is_back_after():
    seen = []
    before = signal.signal(signal.SIGTERM, lambda *_: seen.append("caller"))
    try:
        with pytest.raises(KeyboardInterrupt), cli._term_as_interrupt() as got:
            signal.raise_signal(signal.SIGTERM)
        assert got == [signal.SIGTERM]
        signal.raise_signal(signal.SIGTERM)
        assert seen == ["caller"]
    finally:
        signal.signal(signal.SIGTERM, before)
