"""The preview's frame cache over the real preview engine on a tiny scene: what it renders first after an
edit, which asked-for frame goes first, and that requests waiting for a frame sleep (they once woke each
other in a loop). Where a test needs the device busy, the engine's own ``render_at`` is wrapped to wait on
an event first (and to record what it rendered); nothing else of the engine is replaced."""

from __future__ import annotations

import threading

import pytest

from conftest import write_tiny_scene
from dyntex_cl.preview import frames as preview_frames
from dyntex_cl.preview.frames import FrameCache

DEADLINE_S = 30.0


class Gated:
    """The real preview engine of a tiny scene of ``fps`` frames a second (a one-second loop), its
    ``render_at`` held while ``gate`` is clear (the device busy) and recording ``(revision, frames)`` of
    each render it made."""

    def __init__(self, folder, fps):
        from dyntex_cl.device.runtime import Runtime
        from dyntex_cl.preview.engine import Engine
        from dyntex_cl.scene.parse import load_scene

        self.folder, self.fps = folder, fps
        self.scene = load_scene(write_tiny_scene(folder, fps=fps))
        self.engine = Engine(Runtime.get(), self.scene)
        self.gate = threading.Event()
        self.gate.set()
        self.rendered = []
        real = self.engine.render_at

        def render_at(frames, revision):
            assert self.gate.wait(DEADLINE_S), "the test never let the device go"
            images, points = real(frames, revision)            # StaleRevision from the engine itself
            self.rendered.append((revision, list(frames)))
            return images, points

        self.engine.render_at = render_at

    @property
    def loop_frames(self) -> int:
        return self.scene.loop_frames

    def edit(self, revision: int) -> None:
        """An edit (a stronger wind) made the engine's scene of ``revision``, as the preview's session does."""
        from dyntex_cl.scene.parse import load_scene

        self.engine.update(load_scene(write_tiny_scene(self.folder, fps=self.fps, strength=2.0)), revision)


@pytest.fixture
def cache(tmp_path):
    made = []

    def make(fps, busy=False):
        gated = Gated(tmp_path / f"scene-{len(made)}", fps)
        if busy:
            gated.gate.clear()                            # the device is busy from the cache's first render
        fc = FrameCache(gated.engine, gated.loop_frames)
        made.append((gated, fc))
        return gated, fc

    yield make
    for gated, fc in made:
        gated.gate.set()
        fc.stop()


def wait_until(fc, predicate) -> None:
    """Wait on the cache's own condition (a request notifies it when it starts waiting for a frame)."""
    with fc.cv:
        assert fc.cv.wait_for(predicate, timeout=DEADLINE_S), "the cache never got there"


def test_waiting_requests_sleep_until_their_frame_is_made(cache, monkeypatch):
    waits = []
    spinning = threading.Event()

    class Counting(threading.Condition):
        def wait(self, timeout=None):
            if threading.current_thread().name.startswith("ask-"):
                waits.append(threading.current_thread().name)
                if len(waits) >= 20:
                    spinning.set()
            return super().wait(timeout)

    monkeypatch.setattr(preview_frames.threading, "Condition", Counting)
    gated, fc = cache(12, busy=True)                      # the device is busy (it holds frame 0's render)
    got = {}
    asks = [threading.Thread(target=lambda f=f: got.setdefault(f, fc.jpeg(f, 1.0)), name=f"ask-{f}")
            for f in (3, 5, 7)]
    for t in asks:
        t.start()
    # all three asleep: each holds the lock from asking until its wait releases it
    wait_until(fc, lambda: {3, 5, 7} <= fc.waiting.keys())
    # woken by each other they would loop thousands of times while the device is busy: give them the
    # chance (a deadline on the event that says so, not a sleep the test relies on)
    assert not spinning.wait(0.3), len(waits)
    waited = len(waits)
    gated.gate.set()
    for t in asks:
        t.join(DEADLINE_S)
    # each waiter went to sleep once or twice
    assert waited < 20, waited
    assert sorted(got) == [3, 5, 7] and all(rev == 0 and data[:2] == b"\xff\xd8" for data, rev in got.values())


def test_an_edit_renders_from_the_frame_the_page_will_show(cache):
    gated, fc = cache(40)
    fc.jpeg(0, 1.0)
    gated.gate.clear()
    fc.hold(True)
    gated.edit(1)
    with fc.cv:
        fc.waiting[3] = True                              # asked for before the edit, far behind it
    fc.new_revision(1, gated.loop_frames, start=23)
    gated.gate.set()
    data, rev = fc.jpeg(23, 1.0, first=23)
    assert rev == 1 and data[:2] == b"\xff\xd8"
    first = next(frames for r, frames in gated.rendered if r == 1)
    assert first == [23]                                  # one frame first, the one the page wants


def test_asked_for_frames_nearest_after_the_playhead_go_first(cache):
    gated, fc = cache(30)
    fc.jpeg(0, 1.0)
    gated.gate.clear()                                    # let requests queue up behind the device
    with fc.cv:
        fc.playhead, fc.cursor = 20, 10
        fc.waiting.update({5: True, 25: True, 21: True})
        fc.jpegs.clear()
        fc.encoding.clear()
        assert fc._next_frames() == [21, 22, 23, 24][:fc.batch]
        fc.playhead = 26
        assert fc._next_frames()[0] == 5              # past the loop's end, 5 comes before 21 and 25
        fc.playhead = 8
        assert fc._next_frames()[0] == 10             # rendering ahead from the cursor, nearer than 21


def ask_across_an_edit(cache, **ask):
    """Frame 30 asked for (with ``ask``) while the device is busy, then an edit to revision 1 starting at
    frame 5: (gated engine, cache, the asking thread, what it got). The device is left busy."""
    gated, fc = cache(40)
    fc.jpeg(0, 1.0)
    gated.gate.clear()
    answer = []

    def run():
        try:
            answer.append(fc.jpeg(30, 1.0, **ask))
        except preview_frames.StaleRevision as exc:
            answer.append(exc)

    t = threading.Thread(target=run)
    t.start()
    wait_until(fc, lambda: 30 in fc.waiting)              # it asked, and sleeps
    fc.hold(True)
    gated.edit(1)
    fc.new_revision(1, gated.loop_frames, start=5)
    return gated, fc, t, answer


def test_a_request_waiting_across_an_edit_is_told_to_ask_again(cache):
    gated, fc, t, answer = ask_across_an_edit(cache, of_revision=True)
    t.join(DEADLINE_S)
    assert len(answer) == 1 and isinstance(answer[0], preview_frames.StaleRevision), answer
    with fc.cv:
        assert 30 not in fc.waiting                       # nothing is rendered for it first
    gated.gate.set()
    data, rev = fc.jpeg(30, 1.0)                          # asked again: the new revision's frame
    assert rev == 1


def test_a_request_for_any_revision_waits_across_an_edit(cache):
    gated, fc, t, answer = ask_across_an_edit(cache)
    gated.gate.set()
    t.join(DEADLINE_S)
    assert len(answer) == 1 and answer[0][1] == 1         # the edited scene's frame 30
