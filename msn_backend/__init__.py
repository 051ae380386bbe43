"""msn-backend: a SLAM backend service. Front-ends publish over Zenoh; one GTSAM iSAM2 graph; neural submaps.

``from msn_backend import Backend, Config, load_config`` runs the backend in-process (see the README's Python
section), with the wire messages (``Keyframe``, ``RelativePose``, ...) from the same place; the service, the CLI
and the benchmarks drive the same ``Backend``.
"""

from __future__ import annotations

from importlib import metadata

try:
    __version__ = metadata.version("msn-backend")
except metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

SCHEMA = ("Keyframe", "RelativePose", "LoopCandidate", "PosePrior", "Pose", "Intrinsics", "RelativeKind", "PoseUpdate",
          "Event", "EventKind", "SchemaError")  # fmt: skip
"""The wire messages a front-end builds and the ones it receives (``msn_backend.schema``)."""

__all__ = ["Backend", "Config", "__version__", "load_config", *SCHEMA]


def __getattr__(name: str):
    # Lazy: ``import msn_backend`` stays cheap (GTSAM and torch load only with the backend itself).
    if name == "Backend":
        from msn_backend.backend import Backend

        return Backend
    if name in ("Config", "load_config"):
        from msn_backend import config

        return getattr(config, name)
    if name in SCHEMA:
        from msn_backend import schema

        return getattr(schema, name)
    raise AttributeError(f"module 'msn_backend' has no attribute {name!r}")
