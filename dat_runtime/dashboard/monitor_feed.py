"""The monitor's live view in Rerun: its completed steps streamed to a :class:`RerunSink`, a batch
at a time (:class:`dat_runtime.runtime.monitor_service.LiveView`)."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

import numpy as np

from dat_runtime.config import Config
from dat_runtime.core import theory
from dat_runtime.dashboard import aggregate
from dat_runtime.dashboard.sink import RerunSink, Target

if TYPE_CHECKING:
    from dat_runtime.runtime.monitor import TraceAssembler

__all__ = ["MonitorFeed"]


class MonitorFeed:
    """Streams a monitor's completed steps to a Rerun sink opened on ``target`` at :meth:`start`;
    ``cfg`` (the run's config) gives the dashboard's settings and the graph's layout."""

    def __init__(self, target: Target, cfg: Config | None = None) -> None:
        self._target = target
        self._cfg = cfg
        self.sink: RerunSink | None = None
        self._done = 0

    def start(self, asm: TraceAssembler) -> None:
        """Open the sink for the run ``asm`` assembles."""
        params = asm.params
        x_star = theory.lemma4(params)[-1]
        lemma4_error = float(np.linalg.norm(params.r_star.mean() - x_star))
        self.sink = RerunSink(
            params,
            asm.theory.ratio**params.stages,
            lemma4_error,
            self._target,
            stage_every=max(1, asm.steps // 100),  # ~100 tensors a run: the live view needs no more
            dashboard=None if self._cfg is None else self._cfg.dashboard,
            positions=aggregate.layout(None if self._cfg is None else self._cfg.graph, params),
        )
        if self.sink.url:
            sys.stderr.write(f"rerun: open {self.sink.url}\n")
            sys.stderr.flush()
        self._asm = asm

    def update(self, upto: int) -> None:
        """Log steps [done, upto)."""
        a, b = self._done, upto
        if b <= a or self.sink is None:
            return
        asm = self._asm
        self.sink.log_steps(
            np.arange(a, b), asm.stages[a:b, :, -1], asm.r[a:b], asm.r_hat[a:b], asm.stages[a:b]
        )
        self.sink.log_network(b - 1, asm.link_counters, asm.link_delivery())
        self._done = b

    def close(self) -> None:
        """Finish the recording (a file target is written now)."""
        if self.sink is not None:
            self.sink.close()

    def stop(self) -> None:
        """Stop a viewer the sink serves (it lives as long as the monitor)."""
        if self.sink is not None:
            self.sink.stop_viewer()
