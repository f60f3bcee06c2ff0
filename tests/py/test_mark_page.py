#!/usr/bin/env python3
"""The `unimem mark` page in a real headless browser: Debian's chromium, driven by playwright.

    .venv/bin/python tests/py/test_mark_page.py

Starts `unimem mark` on a copy of data-samples/xarm_tapscooppour_v21 (task TapScoopPour) with a
temporary marks file, then in the page: picks episode 1, steps to a frame with the keyboard (the
cameras must show that very frame: the data-samples draw each frame's index into its pixels), picks
an event type, places a mark with the keyboard, reloads the page and sees the mark, and reads the
marks file to find exactly that episode/event/frame; then moves the mark (`m`, then a drag) and
deletes it. On the v3.0
Panda sample (several episodes per mp4) the cameras must show the picked episode's frame. Ctrl-C
(SIGINT) must stop the server cleanly.

The binary: $UNIMEM_BIN, else $CARGO_TARGET_DIR/debug/unimem (default ~/.cache/unimem/target).
The browser: $CHROMIUM, else `chromium` on PATH. Without chromium the test is skipped with a
message (./setup.sh installs it); playwright's own browser download is never used.
Prints one line per test and "N passed, M failed"; exit 1 on any failure.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sim"))

import numpy as np  # noqa: E402
from unimem_sim.frame_pattern import decode_unimem  # noqa: E402

TMP = Path(tempfile.mkdtemp(prefix="unimem_mark_"))


def unimem_bin() -> Path:
    if os.environ.get("UNIMEM_BIN"):
        return Path(os.environ["UNIMEM_BIN"])
    target = Path(os.environ.get("CARGO_TARGET_DIR") or Path.home() / ".cache/unimem/target")
    return target / "debug" / "unimem"


def chromium() -> str | None:
    c = os.environ.get("CHROMIUM")
    if c:
        return c if Path(c).is_file() else None
    return shutil.which("chromium") or shutil.which("chromium-browser")


class MarkServer:
    """`unimem mark` on a copy of the bundled xArm sample, on a free port."""

    def __init__(self, marks: Path, sample="xarm_tapscooppour_v21", task="TapScoopPour"):
        self.dataset = TMP / sample
        if not self.dataset.exists():
            shutil.copytree(REPO / "data-samples" / sample, self.dataset)
        self.marks = marks
        exe = unimem_bin()
        assert exe.is_file(), f"{exe}: no unimem binary (cargo build, or set UNIMEM_BIN)"
        self.proc = subprocess.Popen(
            [str(exe), "mark", "--dataset", str(self.dataset), "--task", task,
             "--marks", str(marks), "--port", "0"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines = []
        deadline = time.time() + 60
        self.url = None
        while time.time() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line)
            m = re.search(r"open (http://127\.0\.0\.1:\d+/)", line)
            if m:
                self.url = m.group(1)
                break
        if not self.url:
            self.proc.kill()
            raise AssertionError(f"unimem mark did not start: {''.join(self.lines)}{self.proc.stderr.read()}")

    def stop(self) -> tuple[int, str]:
        """Ctrl-C, as a person would; returns the exit code and the rest of stdout."""
        self.proc.send_signal(signal.SIGINT)
        try:
            out, err = self.proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
            raise AssertionError(f"unimem mark ignored Ctrl-C: {out}{err}")
        return self.proc.returncode, out + err


def launch(pw, exe):
    return pw.chromium.launch(
        executable_path=exe, headless=True,
        # No network here: keep Chromium from calling Google's services.
        args=["--no-sandbox", "--disable-background-networking", "--disable-component-update",
              "--disable-sync", "--no-first-run", "--disable-gpu"])


def wait_saved(page):
    page.wait_for_function("document.getElementById('status').dataset.state === 'saved'", timeout=15000)


def read_marks(path: Path):
    return json.loads(path.read_text())


def frame_label(page) -> str:
    return page.inner_text("#frame-label")


def shown_frames(page) -> list[dict]:
    """The frame and episode index each camera shows, read from the data-samples' bit pattern."""
    shots = page.evaluate("""async () => {
      const out = [];
      for (const v of document.querySelectorAll('#videos video')) {
        if (v.seeking || v.readyState < 2) await new Promise((r) => v.addEventListener('seeked', r, { once: true }));
        const c = document.createElement('canvas');
        c.width = v.videoWidth; c.height = v.videoHeight;
        const g = c.getContext('2d');
        g.drawImage(v, 0, 0);
        out.push({ w: c.width, h: c.height, data: Array.from(g.getImageData(0, 0, c.width, c.height).data) });
      }
      return out;
    }""")
    return [decode_unimem(np.array(s["data"], np.uint8).reshape(s["h"], s["w"], 4)[:, :, :3]) for s in shots]


def wait_ready(page):
    page.wait_for_function("document.getElementById('status').textContent === 'ready'", timeout=20000)


def test_mark_in_browser(exe):
    from playwright.sync_api import sync_playwright

    marks = TMP / "marks" / "tap.json"
    srv = MarkServer(marks)
    foreign = []
    try:
        with sync_playwright() as pw:
            browser = launch(pw, exe)
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.on("request", lambda r: None if r.url.startswith(srv.url) else foreign.append(r.url))
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(srv.url)
            wait_ready(page)
            assert page.inner_text("#task-name") == "TapScoopPour"
            assert page.locator(".event-type").count() == 5

            # episode 1, then frame 23 with the keyboard: 3 x →, 2 x Shift+→
            page.select_option("#episode", "1")
            page.wait_for_function("document.getElementById('frame-label').textContent.startsWith('frame 0 / 602')")
            for _ in range(3):
                page.keyboard.press("ArrowRight")
            for _ in range(2):
                page.keyboard.press("Shift+ArrowRight")
            page.keyboard.press("ArrowLeft")
            assert frame_label(page).startswith("frame 22 / 602"), frame_label(page)

            # the page shows the episode: cameras, the task's six signals, the rules' detections
            assert page.locator("#videos video").count() == 2
            assert page.locator("#plots canvas").count() == 6
            assert page.locator(".det").count() == 5, page.inner_text("#marks")
            page.wait_for_function(
                "[...document.querySelectorAll('#videos video')].every(v => v.readyState >= 1 && !v.error)",
                timeout=20000)
            for shown in shown_frames(page):
                assert (shown["episode_index"], shown["frame_index"]) == (1, 22), shown

            # event type 2 (grab) with its number key, then the mark with `m`
            page.keyboard.press("2")
            assert page.get_attribute(".event-type.selected", "data-event") == "grab"
            page.keyboard.press("m")
            wait_saved(page)
            assert page.locator('.mark[data-event="grab"][data-frame="22"]').count() == 1
            assert "1 mark" in page.inner_text("#episode option[value='1']")

            # after a reload the page comes back on episode 1 with the mark
            page.reload()
            wait_ready(page)
            assert page.input_value("#episode") == "1"
            assert page.locator('.mark[data-event="grab"][data-frame="22"]').count() == 1
            assert read_marks(marks) == {
                "task": "TapScoopPour",
                "episodes": [{"episode_index": 1, "events": [{"event": "grab", "frame": 22}]}],
            }, marks.read_text()

            # select the mark, move it 10 frames on with `m`, then delete it
            page.click('.mark[data-event="grab"][data-frame="22"]')
            page.keyboard.press("Shift+ArrowRight")
            page.keyboard.press("m")
            wait_saved(page)
            assert read_marks(marks)["episodes"] == [
                {"episode_index": 1, "events": [{"event": "grab", "frame": 32}]}]
            # drag it along its lane in the timeline to frame 100
            box = page.locator("#timeline").bounding_box()
            x_of = lambda f: box["x"] + 96 + f / 602 * (box["width"] - 96 - 10)  # noqa: E731  (page.html's LEFT/RIGHT)
            y = box["y"] + 3 + 1 * 20 + 10  # lane 1 (grab)
            page.mouse.move(x_of(32), y)
            page.mouse.down()
            page.mouse.move(x_of(60), y, steps=4)
            page.mouse.move(x_of(100), y, steps=4)
            page.mouse.up()
            wait_saved(page)
            assert read_marks(marks)["episodes"] == [
                {"episode_index": 1, "events": [{"event": "grab", "frame": 100}]}], marks.read_text()
            assert frame_label(page).startswith("frame 100 / 602"), frame_label(page)
            # still selected after the drag: Delete removes it
            page.keyboard.press("Delete")
            wait_saved(page)
            assert page.locator(".mark").count() == 0
            assert read_marks(marks) == {"task": "TapScoopPour", "episodes": []}
            assert not errors, errors
            browser.close()
        assert not foreign, f"the page fetched other addresses: {foreign}"
        assert not list(marks.parent.glob(".*partial")), "a temporary marks file was left behind"
    finally:
        rc, out = srv.stop()
    assert rc == 0 and "stopped:" in out, (rc, out)


def test_v30_video_offsets(exe):
    """v3.0 packs episodes into one mp4: the page must show episode 3's own frames."""
    from playwright.sync_api import sync_playwright

    srv = MarkServer(TMP / "marks" / "updown.json", sample="panda_sim_v30", task="UpDown")
    try:
        with sync_playwright() as pw:
            browser = launch(pw, exe)
            page = browser.new_page()
            page.goto(srv.url)
            wait_ready(page)
            page.select_option("#episode", "3")
            page.wait_for_function("document.getElementById('frame-label').textContent.startsWith('frame 0 / 69')")
            page.keyboard.press("End")
            for _ in range(3):
                page.keyboard.press("Shift+ArrowLeft")
            assert frame_label(page).startswith("frame 39 / 69"), frame_label(page)
            page.wait_for_function("[...document.querySelectorAll('#videos video')].every(v => v.readyState >= 1)")
            shown = shown_frames(page)
            assert len(shown) == 2 and all((s["episode_index"], s["frame_index"]) == (3, 39) for s in shown), shown
            browser.close()
    finally:
        rc, out = srv.stop()
    assert rc == 0, out


def main() -> int:
    exe = chromium()
    if not exe:
        where = f"$CHROMIUM={os.environ['CHROMIUM']} is not a file" if os.environ.get("CHROMIUM") else "no chromium on PATH"
        print(f"SKIP test_mark_page: chromium is not installed ({where}); ./setup.sh installs it (apt-get install chromium)")
        return 0
    try:
        import playwright  # noqa: F401
    except ImportError:
        print("FAIL test_mark_page: python package playwright is missing from this venv (./setup.sh installs tests/py/requirements.txt)")
        return 1
    tests = [(n, f) for n, f in sorted(globals().items()) if n.startswith("test_") and callable(f)]
    passed = failed = 0
    try:
        for n, f in tests:
            t0 = time.time()
            try:
                f(exe)
                passed += 1
                print(f"PASS {n} ({time.time() - t0:.1f}s)")
            except Exception:
                failed += 1
                print(f"FAIL {n}\n{traceback.format_exc()}")
    finally:
        shutil.rmtree(TMP, ignore_errors=True)
    print(f"{passed} passed, {failed} failed")
    return 1 if failed or not tests else 0


if __name__ == "__main__":
    sys.exit(main())
