"""``dat-runtime monitor``: the results directory a monitor may write into."""

from __future__ import annotations

from pathlib import Path

from dat_runtime import results
from dat_runtime.app.report import default_out
from dat_runtime.errors import ConfigError
from dat_runtime.runtime import journal

__all__ = ["prepare_out"]


def prepare_out(out: Path | None, *, overwrite: bool, resume: bool) -> Path:
    """The results directory of a monitor (``results/run-<time>`` when ``out`` is None), made
    ready.  A directory holding a monitor's journal is taken only with ``resume`` (continue that
    run) or ``overwrite`` (start afresh)."""
    out = out or default_out("run")
    results.prepare_dir(out, overwrite or resume)
    if (out / journal.NAME).exists() and not (overwrite or resume):
        raise ConfigError(
            f"--out {out}: holds a monitor's journal; pass --resume to continue that run or "
            "--overwrite to start afresh"
        )
    return out
