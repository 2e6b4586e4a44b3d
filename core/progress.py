"""What a render reports while it runs and when it ends: the progress handed to the
caller after every pass, the stats (phases, counters, warnings, the scene analysis), and
the exception that cancels a pass.  A leaf module: the render loop (core.render), the
worker processes (core.processes) and the integrators all use it, and it uses none of them.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Progress:
    pass_index: int          # passes finished so far
    passes_total: int        # 0 = bounded by time only
    elapsed: float
    time_limit: float
    fraction: float          # 0..1, by passes or by time, whichever is nearer its end
    message: str
    noise_estimate: float | None = None   # the film's estimated relMSE (core.film), None: unknown
    noise_target: float = 0.0             # the relMSE to stop at (0 = none)


@dataclass
class RenderStats:
    algorithm: str = ""
    passes: int = 0
    cancelled: bool = False
    phases: dict = field(default_factory=dict)       # phase name -> seconds
    counters: dict = field(default_factory=dict)     # rays traced, photons, ...
    warnings: list = field(default_factory=list)
    dropped_samples: int = 0
    # Scene analysis: {"enabled": [...], "skipped": [...], "reasons": {name: why}}.
    effects: dict = field(default_factory=lambda: {"enabled": [], "skipped": [], "reasons": {}})
    auto_choice: dict = field(default_factory=dict)   # {"algorithm", "reason"} when auto
    summed: set = field(default_factory=set)          # counters that add up over passes
    pass_indices: list = field(default_factory=list)  # global indices of the passes completed
    partial_passes: list = field(default_factory=list)  # passes cut short (their chunks are kept)
    noise_estimate: float | None = None  # the film's estimated relMSE at the end (core.film)
    stopped_by: str = ""     # the rule that ended the render: passes, time, noise_target, cancelled

    def add_time(self, phase: str, seconds: float) -> None:
        self.phases[phase] = self.phases.get(phase, 0.0) + seconds

    def count(self, name: str, amount: int) -> None:
        self.counters[name] = self.counters.get(name, 0) + int(amount)
        self.summed.add(name)

    def summed_counters(self) -> dict:
        """The counters that add up over passes (kept by ``count``)."""
        return {name: self.counters[name] for name in self.summed}

    def as_dict(self) -> dict:
        return {
            "algorithm": self.algorithm, "passes": self.passes, "cancelled": self.cancelled,
            "phases": {k: round(v, 6) for k, v in self.phases.items()},
            "counters": dict(self.counters), "warnings": list(self.warnings),
            "dropped_samples": self.dropped_samples,
            "effects": {k: (list(v) if isinstance(v, list) else dict(v)) for k, v in self.effects.items()},
            "auto": dict(self.auto_choice),
            "noise_estimate": self.noise_estimate, "stopped_by": self.stopped_by,
        }


class Cancelled(Exception):
    """Raised inside a pass when ``should_stop`` turns true.  The chunks of the pass already
    added to the film stay: the film counts samples per pixel, so each pixel is still an
    unbiased average and a cancelled first pass still shows what it reached."""
