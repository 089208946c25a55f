"""Image metrics (Appendix B.3, section 4.3.3) and image readers (text, .npy, .npz, .gwy)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from scipy import ndimage

from afm_lab.analysis.images import (
    THESIS_THRESHOLD,
    log_spectrum,
    psd_fast_axis,
    sharpness_radius,
    trace_retrace_rms,
)
from afm_lab.analysis.io_images import GwyFormatError, load_image, parse_gwy
from afm_lab.errors import InputError


# -- a small GWY writer, written for these tests from the published format --------------
def _cstr(s: str) -> bytes:
    return s.encode() + b"\0"


def _component(name: str, value) -> bytes:
    if isinstance(value, bool):
        return _cstr(name) + b"b" + struct.pack("<?", value)
    if isinstance(value, int):
        return _cstr(name) + b"i" + struct.pack("<i", value)
    if isinstance(value, float):
        return _cstr(name) + b"d" + struct.pack("<d", value)
    if isinstance(value, str):
        return _cstr(name) + b"s" + _cstr(value)
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value, dtype="<f8").ravel()
        return _cstr(name) + b"D" + struct.pack("<I", arr.size) + arr.tobytes()
    if isinstance(value, tuple) and value[0] == "object":
        return _cstr(name) + b"o" + _object(value[1], value[2])
    raise TypeError(value)


def _object(type_name: str, components: dict) -> bytes:
    body = b"".join(_component(k, v) for k, v in components.items())
    return _cstr(type_name) + struct.pack("<I", len(body)) + body


def _datafield(data: np.ndarray, xreal=1e-6, yreal=1e-6) -> tuple:
    unit = ("object", "GwySIUnit", {"unitstr": "m"})
    return ("object", "GwyDataField", {"xres": int(data.shape[1]), "yres": int(data.shape[0]), "xreal": xreal,
                                       "yreal": yreal, "si_unit_xy": unit, "si_unit_z": unit, "data": data})


def write_gwy(path, channels: dict[str, np.ndarray]) -> None:
    comps = {}
    for i, (title, data) in enumerate(channels.items()):
        comps[f"/{i}/data"] = _datafield(data)
        comps[f"/{i}/data/title"] = title
        comps[f"/{i}/data/visible"] = True
    path.write_bytes(b"GWYP" + _object("GwyContainer", comps))


# -- synthetic images -------------------------------------------------------------------
def grains(n=256, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((n, n))
    yy, xx = np.ogrid[:n, :n]
    for _ in range(40):
        y, x = rng.integers(0, n, 2)
        r = rng.integers(4, 20)
        img[(yy - y) ** 2 + (xx - x) ** 2 < r * r] += 1.0
    return img


def test_sharpness_radius_rises_with_high_frequency_content():
    """The same grains, blurred less and less: more high-frequency content, larger radius
    (Table 4.5's ordering: sharper image -> larger radius)."""
    img = grains()
    radii = [sharpness_radius(ndimage.gaussian_filter(img, s) if s else img) for s in (8, 4, 2, 1, 0.5, 0)]
    assert all(b > a for a, b in zip(radii, radii[1:])), radii
    assert 0.015 < radii[0] < radii[-1] < 0.1  # same range as Table 4.5 (0.039 - 0.070)


def test_sharpness_radius_matches_b3_loop_transcription():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, size=(24, 20)).astype(float)
    # B.3 on an image already spanning 0..255: gray = image; x = gray + 1.
    img[0, 0], img[0, 1] = 0.0, 255.0
    scale = 512 * 512 / img.size
    Z = np.log(1 + np.abs(np.fft.fftshift(np.fft.fft2(img + 1))) * scale)
    thres = 9.0
    XX = np.arange(-0.5, 0.5, 1 / 24)[:24]
    YY = np.arange(-0.5, 0.5, 1 / 20)[:20]
    dist = [np.sqrt(XX[i] ** 2 + YY[j] ** 2) for i in range(24) for j in range(20) if not Z[i, j] < thres]
    assert sharpness_radius(img, threshold=thres) == pytest.approx(np.mean(dist), rel=1e-12)
    assert np.allclose(log_spectrum(img), Z)
    assert sharpness_radius(np.zeros((8, 8)), threshold=THESIS_THRESHOLD) == 0.0


def test_psd_fast_axis_peaks_at_the_line_frequency():
    n = 128
    x = np.arange(n)
    img = np.tile(np.sin(2 * np.pi * 0.125 * x), (16, 1)) + 0.01 * np.arange(16)[:, None]
    freq, psd = psd_fast_axis(img, pixel_size=2.0)  # 2 nm per pixel
    assert freq[np.argmax(psd)] == pytest.approx(0.125 / 2.0)
    # Parseval-ish: PSD integrates to the line variance (0.5) within the Hann leakage.
    assert np.sum(psd) * (freq[1] - freq[0]) == pytest.approx(0.5, rel=0.05)


def test_trace_retrace_rms():
    rng = np.random.default_rng(2)
    trace = rng.normal(size=(32, 64))
    noise = 0.1 * rng.normal(size=(32, 64))
    rms, per_line = trace_retrace_rms(trace, trace + noise)
    assert rms == pytest.approx(np.sqrt(np.mean(noise**2)))
    assert per_line.shape == (32,)
    rms_flip, _ = trace_retrace_rms(trace, trace[:, ::-1], flip_retrace=True)
    assert rms_flip == 0.0
    offset_only, _ = trace_retrace_rms(trace, trace + 5.0, remove_line_offsets=True)
    assert offset_only == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(InputError):
        trace_retrace_rms(trace, trace[:, :10])


def test_gwy_round_trip_with_own_writer(tmp_path):
    rng = np.random.default_rng(4)
    h_trace, h_retrace, phase = rng.normal(size=(3, 16, 24))
    p = tmp_path / "scan.gwy"
    write_gwy(p, {"Height": h_trace, "Height (retrace)": h_retrace, "Phase": phase})
    img = load_image(p)
    assert list(img.channels) == ["Height", "Height (retrace)", "Phase"]
    assert np.array_equal(img.channels["Height"], h_trace)
    assert img.channels["Phase"].shape == (16, 24)
    assert img.pixel_size == pytest.approx(1e-6 / 24) and img.pixel_unit == "m"
    t, r = img.trace_retrace()
    assert np.array_equal(t, h_trace) and np.array_equal(r, h_retrace)
    top = parse_gwy(p.read_bytes())
    assert top.type_name == "GwyContainer" and top["/0/data/visible"] is True


def test_gwy_malformed_files_raise_one_line_input_errors(tmp_path):
    good = b"GWYP" + _object("GwyContainer", {"/0/data": _datafield(np.zeros((4, 4))), "/0/data/title": "Z"})
    cases = {
        "magic": b"GWYQ" + good[4:],
        "truncated": good[:-10],
        "bad_type": b"GWYP" + _cstr("GwyContainer") + struct.pack("<I", 4) + b"a\0z\0",
        "no_fields": b"GWYP" + _object("GwyContainer", {"/0/meta": "x"}),
        "wrong_size": b"GWYP" + _object("GwyContainer", {"/0/data": ("object", "GwyDataField",
                                                                      {"xres": 5, "yres": 4, "data": np.zeros(16)})}),
    }
    for name, blob in cases.items():
        p = tmp_path / f"{name}.gwy"
        p.write_bytes(blob)
        with pytest.raises(InputError) as info:
            load_image(p)
        assert "\n" not in str(info.value), name
    with pytest.raises(GwyFormatError):
        parse_gwy(cases["truncated"])


def test_text_npy_npz_readers(tmp_path):
    rng = np.random.default_rng(6)
    a = rng.normal(size=(8, 10))
    np.savetxt(tmp_path / "m.txt", a, header="Gwyddion ASCII export\nwidth 1 um")
    np.savetxt(tmp_path / "m.csv", a, delimiter=",")
    np.save(tmp_path / "m.npy", a)
    np.savez(tmp_path / "m.npz", trace=a, retrace=a * 2)
    assert np.allclose(load_image(tmp_path / "m.txt").first(), a)
    assert np.allclose(load_image(tmp_path / "m.csv").first(), a)
    assert np.array_equal(load_image(tmp_path / "m.npy").first(), a)
    assert load_image(tmp_path / "m.npy").trace_retrace() is None
    t, r = load_image(tmp_path / "m.npz").trace_retrace()
    assert np.array_equal(r, a * 2)
    (tmp_path / "bad.txt").write_text("1 2 3\n4 5\n")
    (tmp_path / "row.txt").write_text("1 2 3\n")
    (tmp_path / "bin.npy").write_bytes(b"\x93NUMPY garbage")
    for bad in ("bad.txt", "row.txt", "bin.npy", "missing.txt"):
        with pytest.raises(InputError):
            load_image(tmp_path / bad)


def test_png_picture_read_as_gray_like_rgb2gray(tmp_path):
    from matplotlib import image as mpimg

    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 256, size=(12, 16, 3)).astype(np.uint8)
    mpimg.imsave(tmp_path / "shot.png", rgb)
    gray = load_image(tmp_path / "shot.png").first()
    expected = rgb.astype(float) @ np.array([0.2989, 0.5870, 0.1140])
    assert gray.shape == (12, 16) and np.allclose(gray, expected, atol=1e-3)
