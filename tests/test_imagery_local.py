"""LocalFolderSource: GSV XML, CSV/JSON sidecar and XMP GPano folders, bad input, the real SF folder."""

from __future__ import annotations

import datetime
import json
import logging
import math
import pickle
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from afford._errors import DataNotFoundError, InputError
from afford.imagery.base import Panorama, PanoramaSource, is_blank_or_partial
from afford.imagery.local import (
    LocalFolderSource,
    detect_format,
    jpeg_end,
    parse_links,
    read_panorama_image,
)


def _jpeg(path: Path, rgb=(200, 30, 10), size=(64, 32)) -> Path:
    """A size[0] x size[1] JPEG filled with ``rgb`` plus a seeded noise band (so it is not blank)."""
    w, h = size
    img = np.empty((h, w, 3), np.uint8)
    img[:] = rgb
    img[h // 2 :, :, 1] = np.random.default_rng(0).integers(0, 60, (h - h // 2, w), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]
    )
    assert ok
    path.write_bytes(buf.tobytes())
    return path


def _gsv_xml(
    pano_id: str, *, lat="37.800476", lng="-122.401380", yaw="261.07", links=(), date="2015-07"
) -> str:
    attrs = f'pano_id="{pano_id}"' if pano_id is not None else ""
    attrs += f' lat="{lat}"' if lat is not None else ""
    attrs += f' lng="{lng}"' if lng is not None else ""
    link_xml = "".join(
        f'<link yaw_deg="{y}" pano_id="{pid}" road_argb="0x80fdf872"><link_text>{street}</link_text></link>'
        for pid, y, street in links
    )
    yaw_attr = f'pano_yaw_deg="{yaw}"' if yaw is not None else ""
    return (
        '<?xml version="1.0" encoding="UTF-8" ?><panorama>'
        f'<data_properties image_width="13312" image_height="6656" image_date="{date}" {attrs} '
        'elevation_egm96_m="11.02"><copyright>(c) test</copyright><text>91 Green St</text>'
        "<region>San Francisco, California</region></data_properties>"
        f'<projection_properties projection_type="spherical" {yaw_attr} tilt_yaw_deg="-69.37" tilt_pitch_deg="2.12"/>'
        f"<annotation_properties>{link_xml}</annotation_properties><model><depth_map>eJzt</depth_map></model></panorama>"
    )


def _gsv_folder(tmp_path: Path) -> Path:
    root = tmp_path / "gsv"
    (root / "metadata_xml").mkdir(parents=True)
    good = {
        "bbb": _gsv_xml("bbb", links=[("aaa", "80.29", "Green St"), ("zzz", "224.04", "Green St")]),
        "aaa": _gsv_xml(
            "aaa", lat="37.8", lng="-122.4", yaw="-10", links=[("bbb", "260.5", "Green St")]
        ),
    }
    for pid, text in good.items():
        (root / "metadata_xml" / f"{pid}.xml").write_text(text)
        _jpeg(root / "panos" / f"{pid}.jpg")
    return root


def test_gsv_xml_folder(tmp_path):
    root = _gsv_folder(tmp_path)
    src = LocalFolderSource(root)
    assert isinstance(src, PanoramaSource) and src.name == "local" and src.format == "gsv-xml"
    panos = list(src)
    assert [p.pano_id for p in panos] == ["aaa", "bbb"]  # sorted by pano_id
    b = src["bbb"]
    assert (b.lat, b.lon, b.heading_deg, b.capture_date, b.source) == (
        37.800476,
        -122.40138,
        261.07,
        "2015-07",
        "gsv",  # Street View metadata: provenance says so
    )
    assert [(link.pano_id, link.yaw_deg, link.street) for link in b.links] == [
        ("aaa", 80.29, "Green St"),
        ("zzz", 224.04, "Green St"),
    ]
    assert src["aaa"].heading_deg == 350.0  # wrapped to [0, 360)
    assert (
        b.extra["elevation_egm96_m"] == 11.02
        and b.extra["tilt_pitch_deg"] == 2.12
        and b.extra["address"] == "91 Green St"
    )
    img = b.load_image()
    assert img.shape == (32, 64, 3) and img.dtype == np.uint8
    assert img[..., 0].mean() > 150 and img[:16, :, 2].mean() < 40  # RGB order, not BGR
    assert src.links == {"aaa": src["aaa"].links, "bbb": b.links}
    assert (
        src.get("zzz") is None and src.get("aaa") is src["aaa"] and "aaa" in src and len(src) == 2
    )
    assert src.skipped == []
    # Records pickle (load_image is a partial of a module function), so builders can use processes.
    assert np.array_equal(pickle.loads(pickle.dumps(b)).load_image(), img)


def test_gsv_xml_bad_records_are_skipped_with_reasons(tmp_path, caplog):
    root = _gsv_folder(tmp_path)
    xml = root / "metadata_xml"
    (xml / "broken.xml").write_text("<panorama><data_properties pano_id='broken'")
    (xml / "nolat.xml").write_text(_gsv_xml("nolat", lat=None))
    (xml / "noyaw.xml").write_text(_gsv_xml("noyaw", yaw=None))
    (xml / "evil.xml").write_text(_gsv_xml("../x"))
    (xml / "noimage.xml").write_text(_gsv_xml("noimage"))
    (xml / "badlat.xml").write_text(_gsv_xml("badlat", lat="97.5"))
    (xml / "renamed.xml").write_text(_gsv_xml("other"))
    (xml / "dtd.xml").write_text(
        '<?xml version="1.0"?><!DOCTYPE p [<!ENTITY e SYSTEM "file:///etc/passwd">]><panorama>&e;</panorama>'
    )
    (xml / "badlink.xml").write_text(
        _gsv_xml(
            "badlink", links=[("../../etc", "10", "x"), ("okay", "nan", "y"), ("fine", "20", "z")]
        )
    )
    for pid in ("broken", "nolat", "noyaw", "badlat", "renamed", "dtd", "badlink"):
        _jpeg(root / "panos" / f"{pid}.jpg")
    with caplog.at_level(logging.WARNING, logger="afford.imagery.local"):
        src = LocalFolderSource(root)
    assert src.pano_ids == ["aaa", "badlink", "bbb"]
    assert [link.pano_id for link in src["badlink"].links] == [
        "fine"
    ]  # unsafe id and NaN yaw dropped
    reasons = {Path(what).stem: why for what, why in src.skipped}
    assert set(reasons) == {
        "broken",
        "nolat",
        "noyaw",
        "evil",
        "noimage",
        "badlat",
        "renamed",
        "dtd",
    }
    assert reasons["broken"].startswith("malformed XML")
    assert reasons["nolat"] == "missing lat"
    assert reasons["noyaw"] == "missing pano_yaw_deg"
    assert "unsafe panorama id '../x'" in reasons["evil"]
    assert reasons["noimage"].startswith("image missing") and "noimage.jpg" in reasons["noimage"]
    assert "out of range" in reasons["badlat"]
    assert "file name says 'renamed'" in reasons["renamed"]
    assert "DTD" in reasons["dtd"]
    assert sum("skipped" in r.message for r in caplog.records) == 8


def _sidecar_folder(tmp_path: Path) -> Path:
    root = tmp_path / "side"
    _jpeg(root / "img" / "one.jpg")
    _jpeg(root / "img" / "two.jpg", rgb=(10, 200, 30))
    return root


def test_sidecar_csv(tmp_path):
    root = _sidecar_folder(tmp_path)
    (root / "panoramas.csv").write_text(
        "pano_id,image,lat,lon,heading_deg,capture_date,links,camera\n"
        "p2,img/two.jpg,60.1699,24.9384,370.5,2020-06-01,p1@90.0@Mannerheimintie;ghost@270@,rig-3\n"
        "p1,img/one.jpg,60.17,24.94,10,,,\n"
        "p3,img/one.jpg,91,24.94,10,,,\n"
        "p4,img/one.jpg,60.17,24.94,,,,\n"
        "../p5,img/one.jpg,60.17,24.94,10,,,\n"
        "p6,img/missing.jpg,60.17,24.94,10,,,\n"
        "p1,img/two.jpg,60.17,24.94,10,,,\n"
    )
    src = LocalFolderSource(root)
    assert src.format == "sidecar" and src.pano_ids == ["p1", "p2"]
    p2 = src["p2"]
    assert (p2.lat, p2.lon, p2.heading_deg, p2.capture_date) == (
        60.1699,
        24.9384,
        pytest.approx(10.5),
        "2020-06-01",
    )
    assert [(link.pano_id, link.yaw_deg, link.street) for link in p2.links] == [
        ("p1", 90.0, "Mannerheimintie"),
        ("ghost", 270.0, ""),
    ]
    assert p2.extra["camera"] == "rig-3"
    assert src["p1"].capture_date is None and src["p1"].links == ()
    assert p2.load_image()[:16, :, 1].mean() > 150
    skipped = dict(src.skipped)
    assert skipped["p3 (" + str(root / "panoramas.csv") + ":4)"].startswith(
        "lat '91' is out of range"
    )
    assert "missing heading_deg" in skipped["p4 (" + str(root / "panoramas.csv") + ":5)"]
    assert any("unsafe panorama id '../p5'" in why for why in skipped.values())
    assert any(why.startswith("image missing") for why in skipped.values())
    csv = root / "panoramas.csv"
    assert (f"p1 ({csv}:8)", f"duplicate pano_id (also {csv}:3)") in src.skipped  # the line to fix, and the one kept
    assert len(src.skipped) == 5


def test_sidecar_json_both_shapes(tmp_path):
    root = _sidecar_folder(tmp_path)
    records = [
        {
            "pano_id": "b",
            "image": "img/two.jpg",
            "lat": 43.47,
            "lon": -80.54,
            "heading_deg": 90,
            "links": [
                {"pano_id": "a", "yaw_deg": 270.0, "street": "Ring Rd"},
                {"pano_id": "c/d", "yaw_deg": 1},
            ],
        },
        {
            "pano_id": "a",
            "image": str(root / "img" / "one.jpg"),
            "lat": 43.471,
            "lon": -80.541,
            "heading_deg": 270,
            "capture_date": "2019-05",
        },
        "not a record",
    ]
    (root / "panoramas.json").write_text(json.dumps(records))
    src = LocalFolderSource(root, format="sidecar")
    assert src.pano_ids == ["a", "b"] and src["a"].capture_date == "2019-05"
    assert [link.pano_id for link in src["b"].links] == ["a"]
    assert src.skipped == [(f"{root / 'panoramas.json'}:3", "record is not an object")]
    (root / "panoramas.json").write_text(json.dumps({"panoramas": records[:1]}))
    assert LocalFolderSource(root).pano_ids == ["b"]


def test_sidecar_whole_file_problems_raise(tmp_path):
    root = _sidecar_folder(tmp_path)
    (root / "panoramas.csv").write_text("pano_id,image,lat,lon\np1,img/one.jpg,1,2\n")
    with pytest.raises(InputError, match=r"panoramas.csv:1: missing column\(s\) heading_deg"):
        LocalFolderSource(root)
    (root / "panoramas.csv").unlink()
    (root / "panoramas.json").write_text("[{")
    with pytest.raises(InputError, match="panoramas.json: malformed JSON"):
        LocalFolderSource(root)
    (root / "panoramas.csv").write_text("pano_id,image,lat,lon,heading_deg\n")
    with pytest.raises(InputError, match="both panoramas.csv and panoramas.json"):
        LocalFolderSource(root)


def test_parse_links_round_trips_the_crawler_format():
    links = parse_links("def@80.29@Green St;ghi@224.04@;;bad id@1@x")
    assert [(link.pano_id, link.yaw_deg, link.street) for link in links] == [
        ("def", 80.29, "Green St"),
        ("ghi", 224.04, ""),
    ]


def _insert_app1_xmp(jpeg: bytes, packet: bytes) -> bytes:
    payload = b"http://ns.adobe.com/xap/1.0/\x00" + packet
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


_ELEMENT_FORM_XMP = b"""<?xpacket begin="" id="W5M0MpCehiHzreSzNTczkc9d"?>
<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">
<rdf:Description rdf:about="" xmlns:GPano="http://ns.google.com/photos/1.0/panorama/" xmlns:exif="http://ns.adobe.com/exif/1.0/">
<GPano:ProjectionType>equirectangular</GPano:ProjectionType>
<GPano:PoseHeadingDegrees>%s</GPano:PoseHeadingDegrees>
<GPano:FullPanoWidthPixels>64</GPano:FullPanoWidthPixels><GPano:CroppedAreaImageWidthPixels>%s</GPano:CroppedAreaImageWidthPixels>
<exif:GPSLatitude>33,52.2806S</exif:GPSLatitude><exif:GPSLongitude>151,12,30E</exif:GPSLongitude>
<GPano:FirstPhotoDate>2021-03-04T05:06:07Z</GPano:FirstPhotoDate>
</rdf:Description></rdf:RDF></x:xmpmeta><?xpacket end="w"?>"""


def test_xmp_folder_written_by_streetlevel_and_by_hand(tmp_path):
    from PIL import Image
    from streetlevel.exif import OutputMetadata, save_with_metadata

    root = tmp_path / "xmp"
    (root / "sub").mkdir(parents=True)
    rgb = np.zeros((32, 64, 3), np.uint8)
    rgb[..., 0] = 220
    meta = OutputMetadata(
        width=64,
        height=32,
        panoid="Gsv_Id-1",
        lat=37.800476,
        lon=-122.401380,
        creator="test",
        is_equirectangular=True,
        date=datetime.datetime(2015, 7, 1),
        heading=math.radians(261.07),
        pitch=math.radians(2.12),
    )
    save_with_metadata(Image.fromarray(rgb), str(root / "sub" / "sl.jpg"), {"quality": 90}, meta)

    plain = _jpeg(tmp_path / "plain.jpg").read_bytes()
    (root / "hand.jpg").write_bytes(_insert_app1_xmp(plain, _ELEMENT_FORM_XMP % (b"-45.5", b"64")))
    (root / "partial.jpg").write_bytes(_insert_app1_xmp(plain, _ELEMENT_FORM_XMP % (b"10", b"32")))
    (root / "noheading.jpg").write_bytes(
        _insert_app1_xmp(
            plain, _ELEMENT_FORM_XMP.replace(b"PoseHeadingDegrees", b"Other") % (b"1", b"64")
        )
    )
    (root / "noxmp.jpg").write_bytes(plain)
    (root / "junk.jpg").write_bytes(b"not a jpeg at all")

    src = LocalFolderSource(root)
    assert src.format == "xmp" and src.pano_ids == ["hand", "sl"]
    sl = src["sl"]
    assert sl.heading_deg == pytest.approx(261.07)
    # streetlevel truncates GPS seconds to 1/100 (0.3 m).
    assert sl.lat == pytest.approx(37.800476, abs=3e-6) and sl.lon == pytest.approx(
        -122.401380, abs=3e-6
    )
    assert sl.capture_date == "2015-07-01" and sl.extra["image_id"] == "Gsv_Id-1"
    assert sl.extra["pose_pitch_deg"] == pytest.approx(2.12)
    assert sl.load_image()[..., 0].mean() > 200
    hand = src["hand"]
    assert hand.heading_deg == 314.5 and hand.capture_date == "2021-03-04T05:06:07Z"
    assert hand.lat == pytest.approx(-(33 + 52.2806 / 60)) and hand.lon == pytest.approx(
        151 + 12 / 60 + 30 / 3600
    )
    reasons = {Path(what).stem: why for what, why in src.skipped}
    assert reasons["partial"].startswith("partial panorama: cropped area 32x")
    assert reasons["noheading"].startswith("no GPano:PoseHeadingDegrees")
    assert reasons["noxmp"] == "no XMP packet (GPano tags) in the JPEG"
    assert reasons["junk"].startswith("cannot read JPEG headers")


def test_load_image_errors_name_the_file(tmp_path):
    good = _jpeg(tmp_path / "good.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(good[: len(good) // 2])
    with pytest.raises(InputError, match=r"cut\.jpg: truncated JPEG"):
        read_panorama_image(tmp_path / "cut.jpg")
    (tmp_path / "noise.jpg").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    with pytest.raises(InputError, match=r"noise\.jpg: not a decodable image"):
        read_panorama_image(tmp_path / "noise.jpg")
    _jpeg(tmp_path / "square.jpg", size=(48, 48))
    with pytest.raises(InputError, match=r"square\.jpg: panorama is 48x48"):
        read_panorama_image(tmp_path / "square.jpg")
    with pytest.raises(InputError, match=r"gone\.jpg: cannot read panorama image"):
        read_panorama_image(tmp_path / "gone.jpg")
    # Through a source: iteration is fine, load_image raises for the dataset builder to log.
    root = tmp_path / "side"
    root.mkdir()
    (root / "cut.jpg").write_bytes(good[: len(good) // 2])
    (root / "panoramas.csv").write_text("pano_id,image,lat,lon,heading_deg\nc,cut.jpg,1,2,3\n")
    (pano,) = LocalFolderSource(root)
    with pytest.raises(InputError, match=r"cut\.jpg: truncated JPEG"):
        pano.load_image()


def _encoded(progressive: bool, *, restarts: int = 0) -> bytes:
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 256, (128, 256, 3), dtype=np.uint8), (5, 5), 0)
    params = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive),
              cv2.IMWRITE_JPEG_RST_INTERVAL, restarts]
    ok, buf = cv2.imencode(".jpg", img, params)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("progressive, restarts", [(False, 0), (False, 2), (True, 0)], ids=["baseline", "restarts", "progressive"])
def test_jpegs_cut_short_are_refused_wherever_they_are_cut(tmp_path, progressive, restarts):
    data = _encoded(progressive, restarts=restarts)
    assert jpeg_end(data) == len(data)
    assert read_panorama_image(_write(tmp_path / "whole.jpg", data)).shape == (128, 256, 3)
    # every cut, and a read for a spread of them (headers, first scan, later scans, the last bytes)
    assert [n for n in range(len(data)) if jpeg_end(data[:n]) is not None] == []
    for n in (2, 300, 700, len(data) // 3, len(data) // 2, 2 * len(data) // 3, len(data) - 100, len(data) - 2, len(data) - 1):
        with pytest.raises(InputError, match=r"cut\.jpg: truncated JPEG"):
            read_panorama_image(_write(tmp_path / "cut.jpg", data[:n]))


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_a_complete_jpeg_with_a_camera_trailer_is_read(tmp_path):
    data = _encoded(False)
    rng = np.random.default_rng(4)
    trailer = b"INSTA360 trailer " + rng.integers(0, 256, 4096, dtype=np.uint8).tobytes() + b"\xff\xda\x00\x10gyro"
    expected = read_panorama_image(_write(tmp_path / "plain.jpg", data))
    assert jpeg_end(data + trailer) == len(data)
    assert np.array_equal(read_panorama_image(_write(tmp_path / "trailer.jpg", data + trailer)), expected)
    # an EXIF-style thumbnail (a whole JPEG with its own end marker) inside APP1 does not end the image early
    thumb = cv2.imencode(".jpg", np.full((8, 16, 3), 100, np.uint8))[1].tobytes()
    app1 = b"Exif\x00\x00" + thumb
    with_thumb = data[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + data[2:]
    assert np.array_equal(read_panorama_image(_write(tmp_path / "thumb.jpg", with_thumb)), expected)
    with pytest.raises(InputError, match="truncated JPEG"):
        read_panorama_image(_write(tmp_path / "thumbcut.jpg", with_thumb[: len(with_thumb) - 500]))


def test_black_and_partial_panoramas_are_detectable(tmp_path):
    root = tmp_path / "side"
    root.mkdir()
    black = np.zeros((32, 64, 3), np.uint8)
    half = black.copy()
    half[:12] = 128  # a stitch whose bottom part is missing
    cv2.imwrite(str(root / "black.jpg"), black)
    cv2.imwrite(str(root / "half.jpg"), half)
    _jpeg(root / "fine.jpg", rgb=(90, 90, 90))
    (root / "panoramas.csv").write_text(
        "pano_id,image,lat,lon,heading_deg\nblack,black.jpg,1,2,3\nhalf,half.jpg,1,2,3\nfine,fine.jpg,1,2,3\n"
    )
    src = LocalFolderSource(root)
    assert [is_blank_or_partial(p.load_image()) for p in src] == [
        True,
        False,
        True,
    ]  # black, fine, half


def test_folder_errors(tmp_path):
    with pytest.raises(DataNotFoundError, match="panorama folder does not exist"):
        LocalFolderSource(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataNotFoundError, match="no panoramas found"):
        LocalFolderSource(tmp_path / "empty")
    with pytest.raises(DataNotFoundError, match="no metadata_xml/ folder"):
        LocalFolderSource(tmp_path / "empty", format="gsv-xml")
    with pytest.raises(InputError, match="unknown local folder format 'zip'"):
        LocalFolderSource(tmp_path / "empty", format="zip")
    with pytest.raises(DataNotFoundError, match="no panorama 'x' here"):
        LocalFolderSource(_gsv_folder(tmp_path))["x"]
    assert detect_format(_gsv_folder(tmp_path / "again")) == "gsv-xml"


@pytest.mark.shared
def test_real_sf_folder(sf_panos):
    src = LocalFolderSource(sf_panos)
    assert src.format == "gsv-xml" and len(src) == 757 and src.skipped == []
    first = next(iter(src))
    assert isinstance(first, Panorama) and first.pano_id == "-00M3CnqY69qU7yFAjhHrQ"
    assert (first.lat, first.lon, first.heading_deg) == (37.800476, -122.401380, 261.07)
    assert len(first.links) == 2 and first.links[0] == type(first.links[0])(
        "OE3HHcy5LF3NymFlAqLlyQ", 80.29, "Green St"
    )
    assert first.capture_date == "2015-07"
    img = first.load_image()
    assert img.shape == (416, 832, 3) and not is_blank_or_partial(img)
    # The link graph is mostly internal: most links point at panoramas in the folder.
    links = [link.pano_id for ls in src.links.values() for link in ls]
    assert sum(pid in src for pid in links) / len(links) > 0.9


def test_a_sidecar_that_is_not_utf8_is_one_error_naming_it(tmp_path):
    # A Latin-1 panoramas.csv (an address "Café St" saved by a spreadsheet) raised UnicodeDecodeError
    # from the header read: the file's first block is decoded before any row, outside the row guard.
    root = _sidecar_folder(tmp_path)
    (root / "panoramas.csv").write_bytes(b"pano_id,image,lat,lon,heading_deg,address\n"
                                         b"p1,img/one.jpg,1,2,3,Caf\xe9 St\n")
    with pytest.raises(InputError, match=r"panoramas.csv:1: malformed CSV \(a sidecar is UTF-8\)"):
        LocalFolderSource(root)
