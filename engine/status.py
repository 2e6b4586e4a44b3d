"""The status line's time-left estimate, shared by F12 renders and the viewport.

No bpy here: it reads only the :class:`core.render.Progress` that every pass reports.
"""
from __future__ import annotations

from ..core.settings import MIN_NOISE_PASSES


def format_seconds(seconds: float) -> str:
    """'8 s', '2 min 05 s', '1 h 03 min' (what a status line has room for)."""
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s" if seconds >= 10 else f"{seconds:.1f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


class TimeLeft:
    """Seconds left of a render, from its pass rate (a pass budget), its time limit and its
    noise target.

    The rate is measured from the end of the first pass on: the first pass also holds the
    set-up (scene analysis, acceleration structure, photon maps of the first pass), which
    the remaining passes do not repeat.  The render ends at whichever rule comes first, so
    the estimate is the smallest.  Toward a noise target: the relMSE of independent passes
    falls as 1/passes (the variance of a mean), so done * estimate / target passes reach it
    (no sooner than MIN_NOISE_PASSES); pppm's falls more slowly (its radius
    shrinks), so there the time is a lower bound.
    """

    def __init__(self):
        self._first_pass_end: float | None = None

    def seconds(self, progress) -> float | None:
        """None while nothing is known (no pass done, or no budget at all)."""
        done, total = int(progress.pass_index), int(progress.passes_total)
        elapsed, limit = float(progress.elapsed), float(progress.time_limit)
        if done >= 1 and self._first_pass_end is None:
            self._first_pass_end = elapsed
        estimates = []
        if limit > 0:
            estimates.append(max(0.0, limit - elapsed))
        per_pass = None
        if done > 1:
            per_pass = (elapsed - self._first_pass_end) / (done - 1)
        elif done == 1:
            per_pass = elapsed
        if total > 0 and per_pass is not None:
            estimates.append(max(0, total - done) * per_pass)
        noise, target = progress.noise_estimate, float(progress.noise_target)
        if target > 0 and noise is not None and per_pass is not None:
            needed = max(done * noise / target, MIN_NOISE_PASSES)
            estimates.append(max(0.0, needed - done) * per_pass)
        return min(estimates) if estimates else None

    def text(self, progress) -> str:
        """' | 12 s left', or '' when nothing is known."""
        left = self.seconds(progress)
        return "" if left is None else f" | {format_seconds(left)} left"


def stop_reason(stats: dict) -> str:
    """Why a render ended, for the final status line: from ``stopped_by`` (core.render:
    passes, time, noise_target, cancelled) and the settings and estimate in ``stats``
    (RenderStats.as_dict plus "settings")."""
    by = stats.get("stopped_by") or ""
    settings = stats.get("settings") or {}
    if by == "passes":
        return f"pass count {int(settings.get('passes', stats.get('passes', 0)))} reached"
    if by == "time":
        return f"time limit {format_seconds(float(settings.get('time_limit', 0.0)))} reached"
    if by == "noise_target":
        estimate = stats.get("noise_estimate")
        measured = f", relMSE {estimate:.3g}" if estimate is not None else ""
        return f"noise target {float(settings.get('noise_target', 0.0)):.3g} reached{measured}"
    if by == "cancelled":
        return "cancelled by the user"
    return by


# What ``auto`` chose in the last render of each scene (by name), F12 or viewport, for the
# panel: {"algorithm", "reason"}.  Written by render threads, read by panels: one dict
# assignment, atomic under the GIL.
_auto_choices: dict[str, dict] = {}


def remember_auto_choice(scene_name: str, choice: dict) -> None:
    _auto_choices[scene_name] = dict(choice)


def auto_choice(scene_name: str) -> dict | None:
    return _auto_choices.get(scene_name)


def forget_auto_choices(*_args) -> None:
    """A file was loaded (bpy.app.handlers.load_post): its scenes have rendered nothing yet,
    though they may share a name ("Scene") with those of the file before."""
    _auto_choices.clear()
