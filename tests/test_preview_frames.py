"""The preview's frame cache with a stand-in engine: what it renders first after an edit, which asked-for
frame goes first, and that requests waiting for a frame sleep (they once woke each other in a loop)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dyntex_cl.preview import frames as preview_frames
from dyntex_cl.preview.frames import FrameCache


class Engine:
    """Renders tiny frames; records which; holds every render while ``gate`` is clear."""

    def __init__(self):
        self.gate = threading.Event()
        self.gate.set()
        self.rendered = []
        self.revision = 0

    def render_at(self, frames, revision):
        self.gate.wait(30)
        if revision != self.revision:
            raise preview_frames.StaleRevision(revision)
        self.rendered.append((revision, list(frames)))
        images = [np.full((4, 6, 4), (f * 9) % 256, np.uint8) for f in frames]
        return images, np.zeros((len(frames), 3, 2), np.float32)

    def render_points(self, frames):
        return np.zeros((len(frames), 3, 2), np.float32)


@pytest.fixture
def cache():
    made = []

    def make(engine, frames):
        fc = FrameCache(engine, frames)
        made.append(fc)
        return fc

    yield make
    for fc in made:
        fc.stop()


def test_waiting_requests_sleep_until_their_frame_is_made(cache, monkeypatch):
    waits = []

    class Counting(threading.Condition):
        def wait(self, timeout=None):
            waits.append(threading.get_ident())
            return super().wait(timeout)

    monkeypatch.setattr(preview_frames.threading, "Condition", Counting)
    engine = Engine()
    engine.gate.clear()                                  # the device is busy
    fc = cache(engine, 12)
    got = {}
    asks = [threading.Thread(target=lambda f=f: got.setdefault(f, fc.jpeg(f, 1.0))) for f in (3, 5, 7)]
    for t in asks:
        t.start()
    threading.Event().wait(0.4)
    waited = len(waits)
    engine.gate.set()
    for t in asks:
        t.join(30)
    # each waiter went to sleep once or twice; woken by each other they would have looped thousands of times
    assert waited < 20, waited
    assert sorted(got) == [3, 5, 7] and all(rev == 0 and data[:2] == b"\xff\xd8" for data, rev in got.values())


def test_an_edit_renders_from_the_frame_the_page_will_show(cache):
    engine = Engine()
    fc = cache(engine, 40)
    fc.jpeg(0, 1.0)
    engine.gate.clear()
    engine.revision = 1
    fc.hold(True)
    with fc.cv:
        fc.waiting[3] = True                              # asked for before the edit, far behind it
    fc.new_revision(1, 40, start=23)
    engine.gate.set()
    data, rev = fc.jpeg(23, 1.0, first=23)
    assert rev == 1
    first = next(frames for r, frames in engine.rendered if r == 1)
    assert first == [23]                                  # one frame first, the one the page wants


def test_asked_for_frames_nearest_after_the_playhead_go_first(cache):
    engine = Engine()
    fc = cache(engine, 30)
    fc.jpeg(0, 1.0)
    engine.gate.clear()                                   # let requests queue up behind the device
    try:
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
    finally:
        engine.gate.set()


def ask_across_an_edit(cache, **ask):
    """Frame 30 asked for (with ``ask``) while the device is busy, then an edit to revision 1 starting at
    frame 5: (cache, engine, the asking thread, what it got). The device is left busy."""
    engine = Engine()
    fc = cache(engine, 40)
    fc.jpeg(0, 1.0)
    engine.gate.clear()
    answer = []

    def run():
        try:
            answer.append(fc.jpeg(30, 1.0, **ask))
        except preview_frames.StaleRevision as exc:
            answer.append(exc)

    t = threading.Thread(target=run)
    t.start()
    threading.Event().wait(0.2)
    engine.revision = 1
    fc.new_revision(1, 40, start=5)
    return fc, engine, t, answer


def test_a_request_waiting_across_an_edit_is_told_to_ask_again(cache):
    fc, engine, t, answer = ask_across_an_edit(cache, of_revision=True)
    try:
        t.join(10)
        assert len(answer) == 1 and isinstance(answer[0], preview_frames.StaleRevision), answer
        with fc.cv:
            assert 30 not in fc.waiting                   # nothing is rendered for it first
    finally:
        engine.gate.set()
    data, rev = fc.jpeg(30, 1.0)                          # asked again: the new revision's frame
    assert rev == 1


def test_a_request_for_any_revision_waits_across_an_edit(cache):
    fc, engine, t, answer = ask_across_an_edit(cache)
    engine.gate.set()
    t.join(30)
    assert len(answer) == 1 and answer[0][1] == 1         # the edited scene's frame 30
