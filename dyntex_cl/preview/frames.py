"""Frames ahead of the page: a per-revision cache of JPEGs (and posed skeletons) filled by one thread.

The page asks for frame N of the loop at its display scale; a frame in the cache is answered at once,
any other is rendered first, with the frames after it in the same device launch (batches grow from 1
to BATCH frames, and to no more than about BATCH_S seconds of rendering: batching buys little on these
devices, and a short batch is what an edit waits for before the device is its own). A second thread
makes the JPEGs of one batch while the next one renders. Between requests the thread renders on from
the last frame asked for, so the loop is in the cache ahead of the playhead. An edit bumps the
revision, which empties the cache and starts again from the frame the page will want first (the one
after the frame it holds while the edit is made).
"""

from __future__ import annotations

import io
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

FIRST_BATCH, BATCH = 1, 4
BATCH_S = 0.1       # a batch takes about this long at most, so that an edit waits little for the device
WAIT_S = 20.0
JPEG_QUALITY = 85


def jpeg_bytes(rgba: np.ndarray, scale: float) -> bytes:
    """A straight-alpha sRGB RGBA frame as JPEG, over mid grey where it is not opaque, scaled."""
    from PIL import Image

    if rgba.shape[-1] == 4 and not (rgba[..., 3] == 255).all():
        a = rgba[..., 3:4].astype(np.float32) / 255.0
        rgb = (rgba[..., :3].astype(np.float32) * a + 128.0 * (1.0 - a) + 0.5).astype(np.uint8)
    else:
        rgb = np.ascontiguousarray(rgba[..., :3])
    img = Image.fromarray(rgb, "RGB")
    if scale != 1.0:
        w, h = img.size
        img = img.resize((max(1, round(w * scale)), max(1, round(h * scale))), Image.BOX)
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


class FrameCache:
    """JPEG frames of the current revision at one scale, rendered ahead by a background thread."""

    def __init__(self, engine, loop_frames: int):
        self.engine = engine
        self.cv = threading.Condition()
        self.revision = 0
        self.loop_frames = loop_frames
        self.scale = 1.0
        self.jpegs: dict = {}                   # frame -> bytes (this revision and scale)
        self.poses: dict = {}                   # frame -> float32 bytes (this revision)
        self.waiting: dict = {}                 # frames asked for (and not yet rendered)
        self.cursor = 0
        self.playhead = 0                       # the frame the page wants first (it says so in its requests)
        self.batch = FIRST_BATCH
        self.stopping = False
        self.held = False
        self.rendered = 0
        self.encoding: set = set()              # frames rendered, their JPEGs being made
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dyntex-preview-jpeg")
        self._encoder = None
        self.thread = threading.Thread(target=self._run, name="dyntex-preview-frames", daemon=True)
        self.thread.start()

    def new_revision(self, revision: int, loop_frames: int, start: int | None = None) -> None:
        """Frames of ``revision`` from now on, rendered from loop frame ``start`` (default: the one the
        page last said it wants first)."""
        with self.cv:
            self.revision, self.loop_frames = revision, loop_frames
            self.playhead = (self.playhead if start is None else start) % loop_frames
            self.cursor = self.playhead
            self.jpegs.clear()
            self.poses.clear()
            self.encoding.clear()
            self.held = False
            self.batch = FIRST_BATCH
            self.cv.notify_all()

    def hold(self, on: bool) -> None:
        """While an edit is validated and built, start no batch and encode no more JPEGs: their frames
        would be stale."""
        with self.cv:
            self.held = on
            self.cv.notify_all()

    def stop(self) -> None:
        """Stop the threads and wait for them: a render left running would outlive the interpreter."""
        with self.cv:
            self.stopping = True
            self.cv.notify_all()
        if self.thread is not threading.current_thread():
            self.thread.join(timeout=120)
        self._pool.shutdown(wait=True)

    def jpeg(self, frame: int, scale: float, first: int | None = None, of_revision: bool = False) -> tuple:
        """(JPEG bytes, revision) of loop frame ``frame`` at ``scale`` (always that scale: the cache holds
        the scale asked last; a request whose scale was replaced while it waited renders its frame alone);
        waits for it to be rendered.
        ``first``: the frame the page wants first now (the next one it plays, or the one it holds when
        paused): frames asked for are rendered nearest after it first. ``of_revision``: the frame is
        wanted of the revision current now (the page's requests): :class:`StaleRevision` when an edit
        comes while it waits; else it waits on for the edited scene's frame."""
        frame %= self.loop_frames
        with self.cv:
            if first is not None:
                self.playhead = first % self.loop_frames
            if scale != self.scale:
                self.scale = scale
                self.jpegs.clear()
                self.encoding.clear()
            deadline = time.monotonic() + WAIT_S
            asked_in = self.revision
            while frame not in self.jpegs:
                if self.stopping:
                    raise TimeoutError("the preview is stopping")
                if of_revision and self.revision != asked_in:
                    # asked for before an edit: the page plays on from elsewhere now, and asks again
                    # for what it still wants (a frame rendered only for this request would delay those)
                    self.waiting.pop(frame, None)
                    raise StaleRevision(asked_in)
                if frame not in self.waiting:
                    # the renderer is woken when there is a new frame to render, and only then: a waiter
                    # that woke every other waiter each time it woke would keep them all spinning
                    self.waiting[frame] = True
                    self.cv.notify_all()
                left = deadline - time.monotonic()
                if left <= 0 or not self.cv.wait(timeout=left):
                    raise TimeoutError(f"frame {frame} was not rendered in {WAIT_S:g} s")
                frame %= self.loop_frames
            if self.scale == scale:
                self.cursor = frame
                return self.jpegs[frame], self.revision
            rev = self.revision
        # another client asked for another scale while this one waited: the cache holds the frame at
        # that scale now, so this one is rendered for this request alone (StaleRevision after an edit)
        images, _ = self.engine.render_at([frame], rev)
        return jpeg_bytes(images[0], scale), rev

    def pose(self, frame: int) -> tuple:
        """(float32 (P, 2) bytes of the posed skeletons, revision) of loop frame ``frame``."""
        with self.cv:
            frame %= self.loop_frames
            rev = self.revision
            data = self.poses.get(frame)
        if data is None:
            data = np.ascontiguousarray(self.engine.render_points([frame])[0], np.float32).tobytes()
        return data, rev

    def _next_frames(self) -> list:
        """The frames to render next (called holding the lock): of the frames asked for and the first
        one missing from the cursor on, the nearest after the playhead (the page plays forward from it;
        after an edit the cursor is the frame it wants first), with those after it while they are
        missing, up to the batch size."""
        F = self.loop_frames
        for f in list(self.waiting):
            if f >= F or f in self.jpegs:
                del self.waiting[f]
        busy, done = self.encoding, self.jpegs
        candidates = [f for f in self.waiting if f not in busy]
        if len(done) + len(busy) < F:
            f = self.cursor % F
            while f in done or f in busy:         # ends: some frame is missing
                f = (f + 1) % F
            candidates.append(f)
        if not candidates:
            return []
        f = min(candidates, key=lambda f: (f - self.playhead) % F)
        out = []
        while f not in done and f not in busy and len(out) < min(self.batch, F):
            out.append(f)
            f = (f + 1) % F
        return out

    def _run(self) -> None:
        while True:
            with self.cv:
                frames = [] if self.held else self._next_frames()
                while not frames and not self.stopping:
                    self.cv.wait()
                    frames = [] if self.held else self._next_frames()
                if self.stopping:
                    return
                rev, scale = self.revision, self.scale
            t0 = time.perf_counter()
            try:
                images, points = self.engine.render_at(frames, rev)
            except StaleRevision:
                continue
            per_frame = (time.perf_counter() - t0) / len(frames)
            with self.cv:
                if rev != self.revision or scale != self.scale:
                    continue
                self.encoding.update(frames)
                self.cursor = (frames[-1] + 1) % self.loop_frames
                self.rendered += len(frames)
                self.batch = max(1, min(BATCH, self.batch * 2, int(BATCH_S / max(per_frame, 1e-6))))
            if self._encoder is not None:
                self._encoder.result()          # one batch encoding while the next renders
            self._encoder = self._pool.submit(self._encode, frames, images, points, rev, scale)

    def _encode(self, frames, images, points, rev: int, scale: float) -> None:
        """JPEGs of a rendered batch, into the cache if the revision and scale still hold; stopped when an
        edit comes (the CPU is the edit's then)."""
        jpegs = []
        try:
            for img in images:
                if self.held or rev != self.revision or scale != self.scale:
                    break
                jpegs.append(jpeg_bytes(img, scale))
        finally:
            with self.cv:
                self.encoding.difference_update(frames)
                if rev == self.revision and scale == self.scale:
                    for f, j, p in zip(frames, jpegs, points):
                        self.jpegs[f] = j
                        self.poses[f] = np.ascontiguousarray(p, np.float32).tobytes()
                        self.waiting.pop(f, None)
                self.cv.notify_all()


class StaleRevision(Exception):
    """The scene changed between choosing frames and rendering them."""
