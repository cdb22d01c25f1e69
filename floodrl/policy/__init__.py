"""SB3 policies for the fleet: the paper's late-fusion network and a CPU-sized variant."""

from __future__ import annotations

from typing import Any

from floodrl.policy.extractors import (
    FAST_SPEC,
    PAPER_SPEC,
    SPECS,
    FleetPolicy,
    LateFusionExtractor,
    LateFusionSpec,
)

__all__ = ["FAST_SPEC", "PAPER_SPEC", "SPECS", "FleetPolicy", "LateFusionExtractor",
           "LateFusionSpec", "policy_kwargs"]


def policy_kwargs(arch: str) -> dict[str, Any]:
    """``policy_kwargs`` for :class:`FleetPolicy` (or SB3's ``MultiInputPolicy``) with a
    late-fusion extractor.

    The extractor is shared by the policy and value heads, and the heads are single linear
    layers on its features (``net_arch=dict(pi=[], vf=[])``): the fusion MLP is the paper's
    last hidden layer. ``normalize_images=False``: the extractor scales the image itself, after
    downsampling it.

    Args:
        arch: ``"paper"`` or ``"fast"``.

    Raises:
        ValueError: On an unknown architecture.
    """
    if arch not in SPECS:
        raise ValueError(f"policy.arch: unknown architecture {arch!r}; expected one of "
                         f"{', '.join(SPECS)}")
    return {
        "features_extractor_class": LateFusionExtractor,
        # The spec itself, not its name, so a saved model rebuilds its own network even after
        # the named presets change.
        "features_extractor_kwargs": {"arch": SPECS[arch]},
        "net_arch": {"pi": [], "vf": []},
        "share_features_extractor": True,
        "normalize_images": False,
    }
