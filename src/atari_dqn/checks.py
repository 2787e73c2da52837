"""The input checks the command and the Python API share: one check, one line for one mistake.

Each check returns the value it accepts (converted where it says so) or raises UserError. With a
`name` the line starts with it (`episodes: must be positive, got 0`), as the API says it; without,
it is the bare line that the command's argparse types raise, which argparse prefixes with the flag
(`argument --episodes: must be positive, got 0`). `text=True` is the command line's form of a
check: the value is the text typed (`10k`, `0.05`); the API takes typed values and refuses text.

This module imports neither torch nor numpy at import time, so that the command's quick
subcommands stay quick.
"""

from __future__ import annotations

import math
import numbers
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from atari_dqn.errors import UserError

if TYPE_CHECKING:
    import torch

MAX_SEED = 2**31 - 1  # the range every generator of a run takes
FRAME_SHAPE = (84, 84)  # one preprocessed screen


def _line(name: str | None, message: str) -> UserError:
    return UserError(f"{name}: {message}" if name else message)


def _shown(value: Any) -> str:
    """`str '10'`, `float 2.5`: a value with its type, for a line about a wrong type."""
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


def whole_number(value: Any, name: str | None = None, *, text: bool = False) -> int:
    """An int (numpy's too; not a bool, not a float); from the command line, a count such as 10k or 1e6."""
    if text:
        from atari_dqn.overrides import parse_count

        try:
            return parse_count(str(value))
        except ValueError as e:
            raise _line(name, str(e)) from None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise _line(name, f"expected a whole number (int), got {_shown(value)}")
    return int(value)


def positive_count(value: Any, name: str | None = None, *, text: bool = False) -> int:
    """A count of at least one: episodes, environments, runs."""
    value = whole_number(value, name, text=text)
    if value <= 0:
        raise _line(name, f"must be positive, got {value}")
    return value


def frame_count(value: Any, name: str | None = None, *, text: bool = False) -> int:
    """A training length in frames: positive and no larger than the config allows."""
    from atari_dqn.config import MAX_FRAMES

    value = positive_count(value, name, text=text)
    if value > MAX_FRAMES:
        raise _line(name, f"at most {MAX_FRAMES:.0e} frames, got {value}")
    return value


def seed(value: Any, name: str | None = None, *, text: bool = False) -> int:
    """A seed: a whole number in [0, 2**31 - 1]."""
    if text:
        try:
            value = int(str(value))
        except ValueError:
            raise _line(name, f"not a whole number: {value!r}") from None
    value = whole_number(value, name)
    if not 0 <= value <= MAX_SEED:
        raise _line(name, f"must be in [0, {MAX_SEED}], got {value}")
    return value


def number(value: Any, name: str | None = None, *, text: bool = False) -> float:
    """A real number as a float (an int is one; a bool or a string is not)."""
    if text:
        try:
            return float(str(value))
        except ValueError:
            raise _line(name, f"not a number: {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _line(name, f"expected a number, got {_shown(value)}")
    return float(value)


def probability(value: Any, name: str | None = None, *, text: bool = False) -> float:
    """A probability, such as epsilon: a number in [0, 1] (NaN is not one)."""
    value = number(value, name, text=text)
    if not 0.0 <= value <= 1.0:
        raise _line(name, f"must be in [0, 1], got {value}")
    return value


def positive_seconds(value: Any, name: str | None = None, *, text: bool = False) -> float:
    """A duration: a finite number of seconds above zero."""
    value = number(value, name, text=text)
    if not (math.isfinite(value) and value > 0):
        raise _line(name, f"must be a positive number of seconds, got {value}")
    return value


def flag(value: Any, name: str) -> bool:
    """True or False (numpy's bool too), not a truthy string such as 'no'."""
    if type(value).__name__ not in ("bool", "bool_"):
        raise _line(name, f"expected True or False, got {_shown(value)}")
    return bool(value)


def choice(value: Any, choices: tuple[str, ...], name: str) -> str:
    if not isinstance(value, str) or value not in choices:
        raise _line(name, f"{value!r} is not one of {', '.join(choices)}")
    return value


def text(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise _line(name, f"expected a str, got {_shown(value)}")
    return value


def path(value: Any, name: str) -> Path:
    """A file or directory name: a str or an os.PathLike (not bytes, not empty)."""
    if isinstance(value, (bytes, bytearray)) or not isinstance(value, (str, os.PathLike)):
        raise _line(name, f"expected a path (str or os.PathLike), got {_shown(value)}")
    try:
        fspath = os.fspath(value)
    except TypeError:
        raise _line(name, f"expected a path (str or os.PathLike), got {_shown(value)}") from None
    if not isinstance(fspath, str) or not fspath:
        raise _line(name, f"expected a path (str or os.PathLike), got {_shown(value)}")
    return Path(fspath)


def config(value: Any, name: str = "config") -> Any:
    """A Config, as api.make_config builds it; a dict of settings is not one."""
    from atari_dqn.config import Config

    if not isinstance(value, Config):
        hint = "; build one with api.make_config(preset, **settings)" if isinstance(value, dict) else ""
        raise _line(name, f"expected a Config (from api.make_config), got {type(value).__name__}{hint}")
    return value


def rng(value: Any, name: str = "rng") -> Any:
    """None or a numpy Generator (np.random.default_rng(seed))."""
    import numpy as np

    if value is not None and not isinstance(value, np.random.Generator):
        raise _line(name, f"expected a numpy.random.Generator (np.random.default_rng(seed)) or None, "
                          f"got {_shown(value)}")
    return value


def observations(value: Any, history_frames: int, name: str = "observations",
                 frame_shape: tuple[int, ...] = FRAME_SHAPE) -> Any:
    """A batch of K >= 1 stacked screens, (K, history_frames, 84, 84) uint8 in [0, 255], or of
    another `frame_shape` (a MinAtar game's (channels, 10, 10): `config.frame_shape`).

    uint8 is the documented type and passes through as it is (a torch uint8 tensor too). Anything
    else that converts to uint8 without loss is converted: a list, an integer or float array whose
    values are all whole numbers in [0, 255]. Frames scaled to [0, 1], NaN, values past 255 or a
    ragged list are refused, as is a single observation without its batch axis.
    """
    import numpy as np

    want = (history_frames, *frame_shape)
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(value, torch.Tensor):
        if value.dtype == torch.uint8:
            _check_shape(tuple(value.shape), want, name)
            return value
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value)
    except (ValueError, TypeError):
        raise _line(name, f"not an array of frames (a ragged list?): expected shape (K, {', '.join(map(str, want))})"
                    ) from None
    _check_shape(array.shape, want, name)
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array)  # torch takes no negative strides
    if array.dtype.kind not in "iuf":
        raise _line(name, f"expected uint8 frames, got dtype {array.dtype}")
    with np.errstate(invalid="ignore"):
        exact = (array >= 0) & (array <= 255)
        if array.dtype.kind == "f":
            exact &= array == np.floor(array)
    if not exact.all():
        raise _line(name, f"values must be whole numbers in [0, 255] (uint8 frames, not scaled ones); "
                          f"these {array.dtype} values are not")
    return array.astype(np.uint8)


def _check_shape(shape: tuple[int, ...], want: tuple[int, ...], name: str) -> None:
    expected = f"(K, {', '.join(map(str, want))})"
    if len(shape) != 1 + len(want) or tuple(shape[1:]) != want:
        hint = "; one observation needs its batch axis: observations[None]" if tuple(shape) == want else ""
        raise _line(name, f"expected a batch of shape {expected}, got shape {tuple(shape)}{hint}")
    if shape[0] == 0:
        raise _line(name, f"an empty batch: expected shape {expected} with K >= 1")


def device(name: str | torch.device = "auto") -> torch.device:
    """`auto` is a CUDA GPU when there is one, else the CPU; `cuda` without a GPU is refused."""
    import torch

    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA GPU is available on this machine (use --device cpu or auto)")
    if name not in ("cpu", "cuda"):
        raise UserError(f"unknown device {name!r}; use auto, cpu or cuda")
    return torch.device(name)
