"""Where the packaged config files live, however the package was installed."""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = "dual_psd_calib"


def config_dir() -> Path:
    """The packaged ``config/`` directory.

    Order: ``$DUAL_PSD_CALIB_CONFIG``; the source tree (editable install,
    tests); ``<prefix>/share/dual_psd_calib/config`` (pip or colcon install).
    """
    env = os.environ.get("DUAL_PSD_CALIB_CONFIG")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parent.parent / "config")
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / "config")
    # colcon: lib/pythonX.Y/site-packages/dual_psd_calib -> share/dual_psd_calib
    parents = Path(__file__).resolve().parents
    if len(parents) > 4:
        candidates.append(parents[4] / "share" / PACKAGE / "config")
    for c in candidates:
        if (c / "irb120.yaml").is_file():
            return c
    return candidates[0]


def config_path(name: str) -> Path:
    return config_dir() / name
