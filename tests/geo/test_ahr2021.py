"""Tests of floodrl.geo.ahr2021 against a loopback server serving the real files in ../shared/data.

The EMS GeoJSON layers are zipped into the official vector-package layout, the SRTM tile stands in
for a GLO-30 tile, and a canned Overpass answer stands in for OpenStreetMap. No test touches the
internet: every URL is on 127.0.0.1.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import time
import warnings
import zipfile
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import geopandas as gpd
import osmnx as ox
import pytest
import shapely

from floodrl.config import Ahr2021Data, EmsProduct
from floodrl.geo.ahr2021 import fetch_ahr2021, fetch_osm_features, glo30_tile_names
from floodrl.geo.download import DownloadError

from .loopback import (
    EMS_DIR,
    HGT,
    OBSERVED_EVENT,
    OBSERVED_EVENT_SHA,
    PRODUCT,
    free_port,
    needs_shared,
    official_zip_bytes,
    reply,
    server_fixture,
)
from .loopback import Server as FileServer

ZIP_PATH = f"/static/activations/EMSR517/{PRODUCT}_vector.zip"
DATE = "2021-07-01T00:00:00Z"


def overpass_answer(lon: float, lat: float) -> dict[str, Any]:
    """Two building ways, a highway way and a bus-stop node near (lon, lat), as Overpass JSON."""
    d = 0.0002
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    nodes = []
    for i, (dx, dy) in enumerate(corners):
        nodes.append({"type": "node", "id": 1 + i, "lat": lat + dy * d, "lon": lon + dx * d})
        nodes.append({"type": "node", "id": 11 + i, "lat": lat + dy * d,
                      "lon": lon + 5 * d + dx * d})
    for i in range(3):
        nodes.append({"type": "node", "id": 21 + i, "lat": lat - 3 * d, "lon": lon + i * 3 * d})
    # A tagged node: a point feature in the same layer as the polygons and lines.
    nodes.append({"type": "node", "id": 30, "lat": lat - 4 * d, "lon": lon,
                  "tags": {"highway": "bus_stop"}})
    ways = [
        {"type": "way", "id": 100, "nodes": [1, 2, 3, 4, 1], "tags": {"building": "house"}},
        {"type": "way", "id": 101, "nodes": [11, 12, 13, 14, 11],
         "tags": {"building": "yes", "building:levels": "2"}},
        {"type": "way", "id": 200, "nodes": [21, 22, 23],
         "tags": {"highway": "residential", "name": "Hauptstraße"}},
    ]
    return {"version": 0.6, "generator": "loopback", "osm3s": {"timestamp_osm_base": DATE},
            "elements": nodes + ways}


OVERPASS_STATUS = (
    "Connected as: 1\nCurrent time: 2021-07-01T00:00:00Z\nAnnounced endpoint: none\n"
    "Rate limit: 2\n2 slots available now.\n"
    "Currently running queries (pid, space limit, time limit, start time):\n")


class Server(FileServer):
    """The loopback file server plus an Overpass API under ``/api``.

    Attributes:
        overpass: The JSON answer of ``POST /api/interpreter``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.overpass: dict[str, Any] = {"elements": []}

    @property
    def queries(self) -> list[str]:
        """Overpass QL of every POST (interpreter) request, in arrival order."""
        with self.lock:
            seen = list(zip(self.requests, self.bodies, strict=True))
        return [query for (method, _), body in seen if method == "POST"
                for query in parse_qs(body.decode()).get("data", [])]

    def answer(self, handler: BaseHTTPRequestHandler, method: str, path: str,
               body: bytes) -> bool:
        if method == "GET" and path == "/api/status":
            reply(handler, 200, OVERPASS_STATUS.encode(), "text/plain")
        elif method == "POST" and path == "/api/interpreter":
            reply(handler, 200, json.dumps(self.overpass).encode(), "application/json")
        else:
            return False
        return True


server = server_fixture(Server)


@pytest.fixture(scope="module")
def official_zip() -> bytes:
    """The real GeoJSON layers zipped like the official vector package (layers at its root)."""
    return official_zip_bytes()


@pytest.fixture
def real_server(server: Server, official_zip: bytes) -> Server:
    server.files[ZIP_PATH] = official_zip
    server.files["/dem/N50E007.hgt"] = HGT.read_bytes()  # N50E006 is not there: 404
    return server


def make_config(server: Server, **product: Any) -> Ahr2021Data:
    fields: dict[str, Any] = {
        "name": PRODUCT, "url": server.base + ZIP_PATH, "sha256": None,
        "member_sha256": {OBSERVED_EVENT: OBSERVED_EVENT_SHA}}
    fields.update(product)
    return Ahr2021Data(products=[EmsProduct(**fields)],
                       dem_url_template=server.base + "/dem/{lat}{lon}.hgt",
                       overpass_date=DATE, retries=2, backoff_s=0.01, timeout_s=5.0)


# --- GLO-30 tile names ----------------------------------------------------------------------


def test_glo30_tiles_of_the_real_aoi() -> None:
    assert glo30_tile_names((6.908, 50.372, 7.133, 50.564)) == [("N50", "E006"), ("N50", "E007")]


def test_glo30_tile_name_rules() -> None:
    assert glo30_tile_names((7.2, 50.1, 7.3, 50.2)) == [("N50", "E007")]
    # An edge on a whole degree does not pull in the next tile.
    assert glo30_tile_names((6.0, 50.0, 7.0, 51.0)) == [("N50", "E006")]
    assert glo30_tile_names((7.0, 50.0, 7.0, 50.0)) == [("N50", "E007")]
    assert glo30_tile_names((-0.5, -0.5, 0.5, 0.5)) == [
        ("S01", "W001"), ("S01", "E000"), ("N00", "W001"), ("N00", "E000")]
    assert glo30_tile_names((-122.5, 37.5, -122.2, 37.9)) == [("N37", "W123")]
    with pytest.raises(ValueError, match="west, south, east, north"):
        glo30_tile_names((7.2, 50.5, 7.1, 50.6))


# --- fetch_ahr2021 --------------------------------------------------------------------------


@needs_shared
def test_fetch_end_to_end_without_osm(real_server: Server, official_zip: bytes,
                                      tmp_path: Path) -> None:
    import rasterio

    raw = tmp_path / "data" / "raw" / "ahr2021"
    config = make_config(real_server)
    with pytest.warns(UserWarning, match="N50E006"):
        paths = fetch_ahr2021(config, raw, fetch_osm=False, progress=False)

    assert paths.osm is None
    assert paths.ems_dirs == [raw / "ems" / PRODUCT]
    layers = sorted(p.name for p in paths.ems_dirs[0].glob("*.json"))
    assert len(layers) == 8 and OBSERVED_EVENT in layers
    assert (raw / "ems" / f"{PRODUCT}_vector.zip").read_bytes() == official_zip
    # Trust on first use: the zip's hash is recorded.
    recorded = json.loads((raw / "checksums.json").read_text())
    assert recorded[f"ems/{PRODUCT}_vector.zip"] == hashlib.sha256(official_zip).hexdigest()
    assert recorded["dem/N50E007.hgt"] == hashlib.sha256(HGT.read_bytes()).hexdigest()
    # The AOI needs N50E006 and N50E007; only N50E007 exists on this server.
    assert paths.dem_tiles == [raw / "dem" / "N50E007.hgt"]
    with rasterio.open(paths.dem_tiles[0]) as dem:
        assert dem.crs.to_epsg() == 4326 and dem.shape == (1201, 1201)
    assert not list(raw.rglob("*.part")) and not list(raw.rglob(".*tmp*"))

    # Second run: everything comes from the cache; only the missing tile is asked for again.
    before = len(real_server.requests)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = fetch_ahr2021(config, raw, fetch_osm=False, progress=False)
    assert again == paths
    assert real_server.requests[before:] == [("GET", "/dem/N50E006.hgt")]


@needs_shared
def test_trust_on_first_use_detects_a_changed_package(real_server: Server, official_zip: bytes,
                                                      tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    config = make_config(real_server)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fetch_ahr2021(config, raw, fetch_osm=False, progress=False)
    (raw / "ems" / f"{PRODUCT}_vector.zip").unlink()
    real_server.files[ZIP_PATH] = official_zip + b"\0"  # the server now has other bytes
    with pytest.raises(DownloadError, match="checksum mismatch") as info:
        fetch_ahr2021(config, raw, fetch_osm=False, progress=False)
    assert str(info.value).startswith(config.products[0].url)
    assert not (raw / "ems" / f"{PRODUCT}_vector.zip").exists()


@needs_shared
def test_pinned_sha256(real_server: Server, official_zip: bytes, tmp_path: Path) -> None:
    good = hashlib.sha256(official_zip).hexdigest()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        paths = fetch_ahr2021(make_config(real_server, sha256=good), tmp_path / "ok",
                              fetch_osm=False, progress=False)
    assert (paths.ems_dirs[0] / OBSERVED_EVENT).is_file()

    raw = tmp_path / "bad"
    with pytest.raises(DownloadError, match="checksum mismatch: expected 0{64}, got " + good):
        fetch_ahr2021(make_config(real_server, sha256="0" * 64), raw, fetch_osm=False,
                      progress=False)
    assert not (raw / "ems" / f"{PRODUCT}_vector.zip").exists()
    assert not (raw / "ems" / PRODUCT).exists()


@needs_shared
def test_member_sha256_mismatch_names_the_member(real_server: Server, tmp_path: Path) -> None:
    config = make_config(real_server, member_sha256={OBSERVED_EVENT: "ab" * 32})
    with pytest.raises(DownloadError) as info:
        fetch_ahr2021(config, tmp_path, fetch_osm=False, progress=False)
    message = str(info.value)
    assert "\n" not in message and OBSERVED_EVENT in message and "checksum mismatch" in message
    assert not (tmp_path / "ems" / PRODUCT).exists()


def test_zip_escaping_the_folder_is_refused(server: Server, tmp_path: Path) -> None:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("EMSR999_AOI01_areaOfInterestA_r1_v1.json", "{}")
        archive.writestr("../evil.txt", "pwned")
    server.files["/evil_vector.zip"] = buffer.getvalue()
    config = make_config(server, name="EMSR999", url=server.base + "/evil_vector.zip",
                         member_sha256={})
    raw = tmp_path / "raw"
    with pytest.raises(DownloadError, match=r"refusing member '\.\./evil\.txt'"):
        fetch_ahr2021(config, raw, fetch_osm=False, progress=False)
    assert not (raw / "ems" / "EMSR999").exists()
    assert not (raw / "ems" / "evil.txt").exists() and not (raw / "evil.txt").exists()


def test_offline_gives_one_line(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{free_port()}/{PRODUCT}_vector.zip"
    config = Ahr2021Data(products=[EmsProduct(name=PRODUCT, url=url)], retries=1,
                         backoff_s=0.01, timeout_s=2.0)
    with pytest.raises(DownloadError) as info:
        fetch_ahr2021(config, tmp_path, progress=False)
    message = str(info.value)
    assert message.startswith(f"{url}: cannot connect (offline?) after 2 tries")
    assert "\n" not in message


def test_bad_config(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no EMS product"):
        fetch_ahr2021(Ahr2021Data(), tmp_path)
    bad = Ahr2021Data(products=[EmsProduct(name="../x", url="http://127.0.0.1:1/x.zip")])
    with pytest.raises(ValueError, match=r"products\[0\]\.name"):
        fetch_ahr2021(bad, tmp_path)


# --- OSM through osmnx ----------------------------------------------------------------------


def test_osm_features_through_osmnx(server: Server, tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # osmnx 2.1 names the Overpass base URL settings.overpass_url (it appends /interpreter).
    monkeypatch.setattr(ox.settings, "overpass_url", server.base + "/api")
    default_settings = ox.settings.overpass_settings
    default_cache = ox.settings.use_cache
    server.overpass = overpass_answer(7.02, 50.47)
    server.fail_503["/api/interpreter"] = 1  # one busy answer, then the data
    aoi = shapely.box(7.0, 50.45, 7.05, 50.5)
    dest = tmp_path / "osm" / "osm.gpkg"

    assert fetch_osm_features(aoi, DATE, dest, timeout_s=5, retries=2, backoff_s=0.01) == dest
    assert len(server.queries) == 2
    query = server.queries[-1]
    assert query.startswith('[out:json][timeout:5][date:"2021-07-01T00:00:00Z"]')
    for tag in ("building", "highway", "waterway", "natural"):
        assert f"['{tag}'" in query

    frame = gpd.read_file(dest, layer="osm")
    assert frame.crs.to_epsg() == 4326
    assert list(frame.columns) == ["building", "highway", "waterway", "natural", "geometry"]
    buildings = frame[frame["building"].notna()]
    assert sorted(buildings["building"]) == ["house", "yes"]
    assert set(buildings.geom_type) == {"Polygon"}
    assert buildings.geometry.within(aoi).all()
    roads = frame[frame["highway"].notna()]
    assert sorted(zip(roads["highway"], roads.geom_type, strict=True)) == [
        ("bus_stop", "Point"), ("residential", "LineString")]
    assert not list(dest.parent.glob(".*"))  # no temporary file left

    # Settings restored; a second call is served by the file.
    assert ox.settings.overpass_settings == default_settings
    assert ox.settings.use_cache == default_cache
    assert ox.settings.overpass_url == server.base + "/api"
    fetch_osm_features(aoi, DATE, dest)
    assert len(server.queries) == 2


def test_osm_unreachable_and_bad_date(tmp_path: Path) -> None:
    aoi = shapely.box(7.0, 50.45, 7.05, 50.5)
    with pytest.raises(ValueError, match="overpass_date"):
        fetch_osm_features(aoi, "2021-07-01", tmp_path / "o.gpkg")
    url = f"http://127.0.0.1:{free_port()}/api"
    started = time.monotonic()
    with pytest.raises(DownloadError) as info:
        fetch_osm_features(aoi, DATE, tmp_path / "o.gpkg", timeout_s=2, retries=1,
                           backoff_s=0.01, overpass_url=url)
    assert time.monotonic() - started < 5  # osmnx's 60 s pause for an unreachable /status
    message = str(info.value)
    assert message.startswith(f"{url}: Overpass query failed after 2 tries: cannot connect")
    assert "\n" not in message
    assert not (tmp_path / "o.gpkg").exists()


@needs_shared
def test_fetch_end_to_end_with_osm(real_server: Server, tmp_path: Path,
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    aoi = shapely.union_all(gpd.read_file(
        EMS_DIR / "EMSR517_AOI15_GRA_PRODUCT_areaOfInterestA_r1_v1.json").geometry.to_numpy())
    centre = aoi.representative_point()
    real_server.overpass = overpass_answer(centre.x, centre.y)
    monkeypatch.setattr(ox.settings, "overpass_url", real_server.base + "/api")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        paths = fetch_ahr2021(make_config(real_server), tmp_path, progress=False)
    assert paths.osm is not None and paths.osm.parent == tmp_path / "osm"
    assert paths.osm.name.startswith("osm_20210701T000000Z_")
    assert len(real_server.queries) == 1
    assert '[date:"2021-07-01T00:00:00Z"]' in real_server.queries[0]
    frame = gpd.read_file(paths.osm)
    assert int(frame["building"].notna().sum()) == 2


@needs_shared
def test_no_dem_tile_at_all_is_an_error(real_server: Server, tmp_path: Path) -> None:
    config = dataclasses.replace(make_config(real_server),
                                 dem_url_template=real_server.base + "/nodem/{lat}{lon}.tif")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DownloadError, match="none of the DEM tiles N50E006, N50E007"):
            fetch_ahr2021(config, tmp_path, fetch_osm=False, progress=False)


@needs_shared
def test_tampered_extracted_member_is_restored(real_server: Server, tmp_path: Path) -> None:
    config = make_config(real_server)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        paths = fetch_ahr2021(config, tmp_path, fetch_osm=False, progress=False)
        member = paths.ems_dirs[0] / OBSERVED_EVENT
        member.write_text("{}")
        fetch_ahr2021(config, tmp_path, fetch_osm=False, progress=False)
    assert hashlib.sha256(member.read_bytes()).hexdigest() == OBSERVED_EVENT_SHA
