"""Cancellation: ``should_stop`` turning true mid-pass ends the render at the next poll and
returns the finished passes plus the chunks of the unfinished pass that were completed
(the film counts samples per pixel, so every pixel stays an unbiased average)."""
import numpy as np

from kaustika.core.render import render
from kaustika.core.settings import RenderSettings

from builders import cornell_scene


class StopAfter:
    """should_stop() that turns true after ``passes_done`` passes plus ``polls`` more polls
    (the integrator polls between chunks of a pass, so this lands inside a pass)."""

    def __init__(self, passes_done: int, polls: int):
        self.passes_done, self.polls = passes_done, polls
        self.images = []
        self.calls_after_stop = 0
        self.stopped = False
        self._polls_in_pass = 0

    def on_pass(self, image, progress):
        self.images.append(image.copy())

    def __call__(self) -> bool:
        if self.stopped:
            self.calls_after_stop += 1
            return True
        if len(self.images) >= self.passes_done:
            self._polls_in_pass += 1
            if self._polls_in_pass > self.polls:
                self.stopped = True
                return True
        return False


def test_cancel_mid_pass_keeps_finished_passes():
    scene = cornell_scene(size=64)
    # 64 x 64 x 48 samples = 196608 per pass: several chunks, so polls happen mid-pass.
    settings = RenderSettings.from_mapping({"passes": 50, "samples_per_pass": 48, "seed": 5})
    stop = StopAfter(passes_done=2, polls=2)
    image, stats = render(scene, settings, on_pass=stop.on_pass, should_stop=stop)
    assert stop.stopped, "the stop request was never polled"
    assert stats.cancelled
    assert stats.passes == 2
    assert len(stop.images) == 2
    # The partial image is the estimate after the last finished pass, except for the leading
    # pixels of the unfinished pass's completed chunks (chunks run over pixels in order).
    changed = np.any(image != stop.images[-1], axis=-1).ravel()
    first_same = int(np.argmin(changed)) if not changed.all() else changed.size
    assert 0 < first_same < changed.size, "the completed chunks should cover a leading run of pixels"
    assert not changed[first_same:].any(), "pixels the unfinished pass never reached must not change"
    assert np.all(np.isfinite(image))
    assert image[..., :3].mean() > 0.0
    # Prompt: after the first true answer nothing keeps polling (no further chunks/passes).
    assert stop.calls_after_stop == 0


def test_cancel_before_first_pass_gives_black_image():
    scene = cornell_scene(size=16)
    settings = RenderSettings.from_mapping({"passes": 4})
    image, stats = render(scene, settings, should_stop=lambda: True)
    assert stats.cancelled and stats.passes == 0
    assert image.shape == (16, 16, 4)
    assert np.all(image[..., :3] == 0.0)


def test_time_budget_stops_with_image():
    """passes = 0 and a tiny time budget: the render stops by itself after >= 1 pass."""
    scene = cornell_scene(size=16)
    settings = RenderSettings.from_mapping({"passes": 0, "time_limit": 0.05})
    image, stats = render(scene, settings)
    assert not stats.cancelled
    assert stats.passes >= 1
    assert np.all(np.isfinite(image)) and image[..., :3].mean() > 0.0
