"""Review s21: the local-folder imagery source (XMP layout) against independent references.

Each test fails on the code as reviewed because of a bug, and passes once it is fixed.
Fixtures are tiny images built here; the streetlevel writer is streetlevel's own code.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from afford.imagery.local import LocalFolderSource


def _streetlevel_download(monkeypatch, path: Path, *, heading_deg: float, date=None) -> None:
    """Write ``path`` exactly as ``streetlevel.streetview.download_panorama`` does (its own code), with
    the tile download replaced by a small in-memory image (there is no network here)."""
    from PIL import Image
    from streetlevel import streetview
    from streetlevel.streetview import streetview as sv_module
    from streetlevel.streetview.panorama import StreetViewPanorama

    rgb = np.zeros((32, 64, 3), np.uint8)
    rgb[..., 0] = 200
    rgb[16:, :, 1] = np.random.default_rng(0).integers(0, 60, (16, 64), dtype=np.uint8)
    monkeypatch.setattr(sv_module, "get_panorama", lambda pano, zoom=5: Image.fromarray(rgb))
    pano = StreetViewPanorama(
        id="n-Zd6bDDL_XOc_jkNgFsGg", lat=37.800476, lon=-122.401380,
        heading=math.radians(heading_deg), date=date,
    )
    assert not pano.is_third_party  # the branch that saves with streetlevel's metadata writer
    path.parent.mkdir(parents=True, exist_ok=True)
    streetview.download_panorama(pano, str(path), zoom=0)


def test_streetlevel_street_view_download_reads_back_the_cars_heading(tmp_path, monkeypatch):
    # streetlevel documents StreetViewPanorama.heading as "0 deg is north, 90 deg is east" (clockwise), and
    # afford's own StreetViewSource takes heading_deg = degrees(heading). download_panorama writes
    # GPano:PoseHeadingDegrees = degrees(-heading) % 360 (streetview.py: heading=-pano.heading), so the XMP
    # reader, which the module docstring says reads XMP "as streetlevel writes them", must give back 90.
    _streetlevel_download(monkeypatch, tmp_path / "xmp" / "east.jpg", heading_deg=90.0)
    src = LocalFolderSource(tmp_path / "xmp")
    assert src.format == "xmp" and src.pano_ids == ["east"], src.skipped
    assert src["east"].heading_deg == pytest.approx(90.0, abs=0.01)  # reads 270.0: the car heading west


def test_streetlevel_street_view_download_keeps_its_capture_month(tmp_path, monkeypatch):
    # streetlevel writes Exif.Image.DateTime = str(pano.date) = "2015-07" for a Street View capture date
    # (CaptureDate.__str__), and afford's StreetViewSource gives capture_date "2015-07" for the same
    # panorama; the XMP reader only accepts "YYYY:MM:DD" there, so the date is dropped.
    from streetlevel.streetview.panorama import CaptureDate

    _streetlevel_download(monkeypatch, tmp_path / "xmp" / "dated.jpg", heading_deg=261.07, date=CaptureDate(2015, 7))
    src = LocalFolderSource(tmp_path / "xmp")
    assert src.pano_ids == ["dated"], src.skipped
    assert src["dated"].capture_date == "2015-07"  # is None


_XMP = b"""<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
<rdf:Description rdf:about="" xmlns:GPano="http://ns.google.com/photos/1.0/panorama/" xmlns:exif="http://ns.adobe.com/exif/1.0/"
 GPano:ProjectionType="equirectangular" GPano:PoseHeadingDegrees="10"
 exif:GPSLatitude="37,48.0286N" exif:GPSLongitude="122,24.0828W"/></rdf:RDF></x:xmpmeta>"""


def _large_header_jpeg(path: Path, width: int, height: int) -> Path:
    """A small JPEG with an XMP GPano packet whose frame header says ``width`` x ``height`` (no pixels are
    decoded to read the metadata, so the claimed size is all that matters to the folder scan)."""
    data = bytearray(cv2.imencode(".jpg", np.zeros((32, 64, 3), np.uint8))[1].tobytes())
    sof = data.find(b"\xff\xc0")
    assert sof > 0
    data[sof + 5 : sof + 9] = struct.pack(">HH", height, width)
    payload = b"http://ns.adobe.com/xap/1.0/\x00" + _XMP
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(bytes(data[:2]) + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + bytes(data[2:]))
    return path


def test_a_panorama_over_pillows_pixel_limit_does_not_crash_the_folder_scan(tmp_path):
    # 24000 x 12000 = 288 Mpx: a stitched DSLR/gigapixel equirectangular is this size, and OpenCV (which
    # decodes the images, limit 2^30 px) reads it. The scan opens each JPEG with Pillow only for its
    # metadata, and Pillow's Image.open raises DecompressionBombError (not an OSError/ValueError) above
    # 178,956,970 px: the whole LocalFolderSource fails with a traceback instead of reading (or skipping,
    # with a reason) that one file.
    root = tmp_path / "xmp"
    _large_header_jpeg(root / "big.jpg", 24000, 12000)
    src = LocalFolderSource(root)  # raises PIL.Image.DecompressionBombError
    assert src.pano_ids == ["big"] or any("big.jpg" in what for what, _ in src.skipped)


def test_build_dataset_over_such_a_folder_is_one_error_line_not_a_traceback(tmp_path, capsys):
    from afford.cli import main

    root = tmp_path / "xmp"
    _large_header_jpeg(root / "big.jpg", 24000, 12000)
    rc = main(["build-dataset", "--source", str(root), "--osm", str(tmp_path / "missing.osm"),
               "--out", str(tmp_path / "ds")])  # raises DecompressionBombError out of main()
    assert rc == 2
    assert "Traceback" not in capsys.readouterr().err
