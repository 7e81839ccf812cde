"""The long commands' progress line: on a terminal only, after a moment, with a truthful ETA."""

from __future__ import annotations

import io

from groundstation.views.progress_line import SHOW_AFTER_S, ProgressLine


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_eta_is_the_rest_of_the_work_at_the_rate_so_far() -> None:
    now = [0.0]
    line = ProgressLine("sim", 30.0, stream=_Tty(), clock=lambda: now[0])
    now[0] = 4.0                         # 12 of 30 simulated seconds in 4 s: 3x, 6 s to go
    text = line.text(12.0, "cf1:mission")
    assert "12.0/30 s simulated" in text and "3.0x" in text and "ETA 0:06" in text
    assert text.endswith("cf1:mission")


def test_nothing_is_drawn_off_a_terminal_or_in_the_first_seconds() -> None:
    now = [0.0]
    quiet = io.StringIO()                # a file or a pipe: isatty() is False
    line = ProgressLine("sim", 30.0, stream=quiet, clock=lambda: now[0])
    now[0] = 10.0
    line.update(20.0)
    line.close()
    assert quiet.getvalue() == ""
    tty = _Tty()
    line = ProgressLine("sim", 30.0, stream=tty, clock=lambda: now[0])
    now[0] += SHOW_AFTER_S / 2
    line.update(1.0)
    assert tty.getvalue() == ""          # a short run stays as quiet as before
    now[0] += SHOW_AFTER_S
    line.update(5.0)
    line.close()
    out = tty.getvalue()
    assert out.startswith("\rsim [") and out.endswith("\n") and "5.0/30 s simulated" in out
