"""What `amsitl reproduce` is asked to fly besides the run configuration: the gains profile
(``default`` = ``controller/gains.toml``, or ``controller/profiles/<name>.toml``) and the
noise seeds (``--seeds 0-9``, ``0,3,5``), each checked before anything runs.
"""

from __future__ import annotations

from pathlib import Path

from controller.gains_file import DEFAULT_PATH as DEFAULT_GAINS_PATH

PROFILES_DIR = DEFAULT_GAINS_PATH.parent / "profiles"
DEFAULT_PROFILE = "default"


class ProfileError(ValueError):
    """A profile name with no gains file."""


class SeedsError(ValueError):
    """A ``--seeds`` text that is no list of seeds."""


def profiles() -> list[str]:
    """The profile names: ``default`` and each ``controller/profiles/<name>.toml``."""
    return [DEFAULT_PROFILE, *sorted(p.stem for p in PROFILES_DIR.glob("*.toml"))]


def profile_path(name: str) -> Path:
    """The gains file of profile ``name``; `ProfileError` (naming the known ones) if none."""
    if name == DEFAULT_PROFILE:
        return DEFAULT_GAINS_PATH
    path = PROFILES_DIR / f"{name}.toml"
    if "/" in name or "\\" in name or not path.is_file():
        raise ProfileError(f"no profile {name!r}; profiles are {', '.join(profiles())}")
    return path


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0-9"`` (inclusive), ``"0,3,5"`` or a mix (``"0-3,7"``) -> the seeds, in order, once each.

    Raises `SeedsError` (its message says what is wrong) on anything else.
    """
    seeds: list[int] = []
    for part in text.split(","):
        lo, dash, hi = part.strip().partition("-")
        try:
            a = int(lo)
            b = int(hi) if dash else a
        except ValueError:
            raise SeedsError(
                f"seeds {text!r}: {part.strip()!r} is not N or N-M (non-negative integers)"
            ) from None
        if a < 0 or b < a:
            raise SeedsError(f"seeds {text!r}: {part.strip()!r} is an empty range")
        seeds += [k for k in range(a, b + 1) if k not in seeds]
    return tuple(seeds)


def profile_file(profile: str) -> str:
    """The gains file of ``profile``, relative to the repository (for reports)."""
    root = DEFAULT_GAINS_PATH.parent.parent
    return str(profile_path(profile).relative_to(root))
