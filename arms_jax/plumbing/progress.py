"""Progress bars with rate and ETA (tqdm), quiet when not on a terminal unless asked."""
from __future__ import annotations

import os
import sys
from typing import Iterable, Optional, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def bar(iterable: Optional[Iterable[T]] = None, *, total: Optional[int] = None, desc: str = "",
        unit: str = "it", disable: Optional[bool] = None, **kw):
    """A tqdm bar showing count, rate and ETA. `ARMS_PROGRESS=0` disables every bar."""
    if disable is None:
        disable = os.environ.get("ARMS_PROGRESS", "1") == "0"
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=disable,
                dynamic_ncols=True, file=sys.stderr, **kw)
