"""The text progress meter: a message from another thread while a task's line is in place
(the calibration's figures are drawn while its profiles report their progress)."""

import io
import threading

from mole_jax._progress import TextProgressMeter


def _bar_then_message(tty: bool) -> str:
    stream = io.StringIO()
    meter = TextProgressMeter(stream, width=4, tty=tty)
    meter.init("profile", total=2, unit="points")
    meter.step(1)
    thread = threading.Thread(target=meter.message, args=("figures written",))
    thread.start()
    thread.join()
    meter.step(2)
    meter.close()
    return stream.getvalue()


def test_a_message_on_a_terminal_replaces_the_task_s_line_which_is_drawn_again():
    text = _bar_then_message(tty=True)
    before, after = text.split("figures written\n")
    # The bar's line is cleared before the message, so the message starts its own line...
    assert before.endswith("\r\033[K... ")
    assert "profile: [##..] 1/2 points" in before
    # ...and the next step draws the bar again, below it.
    assert after.startswith("\rprofile: [####] 2/2 points")


def test_a_message_off_a_terminal_is_one_plain_line():
    lines = _bar_then_message(tty=False).splitlines()
    assert "... figures written" in lines
    assert not any("\r" in line or "\033" in line for line in lines)
