"""Screenshots the review layout of a run's recording at one trial (the README's picture).

    Xvfb :99 -screen 0 3840x2400x24 &        # the pointer (screen centre) off the window
    DISPLAY=:99 python docs/screenshot_review.py RUN TRIAL docs/review.png [TIMELINE]

Starts a native viewer on port 9877, opens the run's recording segments, moves the time
cursor to ``TRIAL`` (on ``TIMELINE``, ``trial`` by default; e.g. ``"object M1"``) and saves the viewer's own screenshot (a capture of the X display gives
black frames with software Vulkan).
"""

from __future__ import annotations

import sys
import time

from rerun.experimental import ViewerClient

from hgrasp_torch.learning.store import RunStore


def main(run: str, trial: int, out: str, timeline: str = "trial") -> None:
    with RunStore.open(run) as store:
        paths = [str(p) for p in store.recording_paths()]
    viewer = ViewerClient.spawn(port=9877, hide_welcome_screen=True)
    try:
        viewer.open(paths)
        time.sleep(8.0)  # loading and the first frames with a software renderer
        viewer.set_time(timeline, sequence=trial, play_state="paused")
        time.sleep(4.0)
        viewer.save_screenshot(out)
        time.sleep(1.0)
    finally:
        viewer.quit()


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3], *sys.argv[4:5])
