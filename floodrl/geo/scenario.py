"""Scenario dispatch: where the raw files of ``data.scenario`` come from.

* ``synthetic`` — generated from the seed, in the real sources' formats, into ``raw_dir``.
* ``ahr2021`` — downloaded (cached, resumable, checksummed) into ``cache_dir``.
* ``local`` — the user's own files, referenced where they lie.

Each returns a :class:`SourceManifest`, the small JSON file the later stages read. Its paths are
stored relative to the repository root where they lie inside it (a copied or moved clone reads
its own files) and resolved against the root on reading (:meth:`SourceManifest.read`).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from floodrl import paths
from floodrl.config import Data
from floodrl.geo.ahr2021 import fetch_ahr2021
from floodrl.geo.sources import SourceError
from floodrl.geo.synthetic import write_synthetic_scenario
from floodrl.io import write_json_atomic

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceManifest:
    """Paths of a scenario's raw sources.

    Attributes:
        scenario: ``synthetic``, ``ahr2021`` or ``local``.
        ems: EMS product folders or vector zips.
        osm: OSM file, or None.
        dem: DEM rasters, possibly empty.
    """

    scenario: str
    ems: list[str]
    osm: str | None = None
    dem: list[str] = field(default_factory=list)

    def write(self, path: Path, root: Path) -> Path:
        """Write as JSON (temporary file, then rename), paths under ``root`` relative to it."""
        return write_json_atomic(path, asdict(self._mapped(lambda p: _relative(p, root))),
                                 nan_as_null=False)

    @classmethod
    def read(cls, path: Path, root: Path) -> SourceManifest:
        """Read a manifest written by :meth:`write`; relative paths are resolved against
        ``root`` (the repository root)."""
        if not path.exists():
            raise SourceError(f"{path}: source manifest not found (run `dvc repro fetch`)")
        try:
            raw = json.loads(path.read_text())
            manifest = cls(**raw)
        except (json.JSONDecodeError, TypeError) as error:
            raise SourceError(f"{path}: not a source manifest: {error}") from None
        return manifest._mapped(lambda p: str(p if Path(p).is_absolute() else Path(root) / p))

    def _mapped(self, change: Callable[[str], str]) -> SourceManifest:
        """This manifest with ``change`` applied to every path."""
        return SourceManifest(self.scenario, [change(p) for p in self.ems],
                              change(self.osm) if self.osm else None,
                              [change(p) for p in self.dem])


def _relative(value: str, root: Path) -> str:
    """``value`` as a POSIX path relative to ``root`` when it lies inside it, else unchanged."""
    path = Path(value)
    base = Path(root).resolve()
    absolute = (path if path.is_absolute() else base / path).resolve()
    return absolute.relative_to(base).as_posix() if absolute.is_relative_to(base) else value


def local_path(value: str | None, key: str, root: Path) -> str | None:
    """The file a ``data.local.*`` value names, or None when unset.

    A relative value is taken against ``root``, then, inside a DVC temporary experiment
    (``dvc exp run --temp``, ``dvc queue start``), against the workspace it was copied from
    (:func:`floodrl.paths.given_path_candidates`), so ``../shared/data/…`` works in both.

    Raises:
        SourceError: Naming ``key`` and every path tried, if none exists.
    """
    if value is None:
        return None
    tried = paths.given_path_candidates(value, root)
    found = next((p for p in tried if p.exists()), None)
    if found is None:
        raise SourceError(f"{value}: file given as {key} not found (tried "
                          + " and ".join(str(p) for p in tried) + ")")
    return str(found)


def prepare_scenario(
    data: Data, raw_dir: Path, cache_dir: Path, root: Path, progress: bool = True
) -> SourceManifest:
    """Produce the raw sources of ``data.scenario``.

    Args:
        data: The ``data`` section of the params.
        raw_dir: Folder for generated files (the stage output).
        cache_dir: Persistent download cache (kept between runs).
        root: Repository root; relative ``data.local.*`` paths are resolved against it.
        progress: Show progress bars on downloads.

    Raises:
        SourceError: On a missing local file; download errors propagate as DownloadError.
    """
    if data.scenario == "synthetic":
        written = write_synthetic_scenario(raw_dir / "synthetic", data.synthetic, data.seed)
        return SourceManifest("synthetic", [str(written.ems_dir)], str(written.osm),
                              [str(written.dem)])
    if data.scenario == "ahr2021":
        fetched = fetch_ahr2021(data.ahr2021, cache_dir / "ahr2021", progress=progress)
        return SourceManifest(
            "ahr2021",
            [str(p) for p in fetched.ems_dirs],
            str(fetched.osm) if fetched.osm else None,
            [str(p) for p in fetched.dem_tiles],
        )
    if data.scenario == "local":
        if not data.local.ems:
            raise SourceError("data.local.ems: required when data.scenario=local")
        ems = [str(local_path(item, "data.local.ems", root)) for item in data.local.ems]
        osm = local_path(data.local.osm, "data.local.osm", root)
        dem = local_path(data.local.dem, "data.local.dem", root)
        if osm is None:
            logger.warning(
                "data.local.osm not set: no buildings in the infra layer, roads/water from "
                "EMS layers, fixed-size damage footprints"
            )
        if dem is None:
            logger.warning("data.local.dem not set: the terrain layer is 0 everywhere")
        return SourceManifest("local", ems, osm, [dem] if dem else [])
    raise SourceError(f"data.scenario: unknown scenario {data.scenario!r}")
