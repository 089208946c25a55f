"""Read AFM images: plain-text matrices, ``.npy`` / ``.npz``, Gwyddion ``.gwy`` and
Gwyddion Simple Field ``.gsf``; write ``.gsf``.

``load_image(path)`` returns an ``ImageSet``: named channels (2-D float arrays, rows =
scan lines), with a ``trace_retrace()`` pair when both scan directions are present.

GWY reader (own implementation of the published format; little-endian throughout): the
file is the magic ``GWYP`` followed by one serialized object. An object is its type name
(NUL-terminated), a uint32 byte size of its components, then the components: name
(NUL-terminated), a one-character type and the value. Types: ``b`` bool (1 byte), ``c``
char, ``i`` int32, ``q`` int64, ``d`` float64, ``s`` NUL-terminated string, ``o`` nested
object; upper case ``C I Q D S O`` are arrays preceded by a uint32 count. Images are
``GwyDataField`` objects (``xres``, ``yres``, ``xreal``, ``yreal``, ``data`` as ``D`` of
yres*xres values, row by row) stored in the top ``GwyContainer`` under ``/N/data``, with
their title under ``/N/data/title``. The reader keeps each field's real size (``xreal``
x ``yreal``: pixels need not be square), offsets (``xoff``/``yoff``) and units
(``si_unit_xy`` / ``si_unit_z``: ``GwySIUnit`` objects with a ``unitstr``).

GSF (Gwyddion Simple Field 1.0, Gwyddion's documented single-channel format; own reader
and writer): the line ``Gwyddion Simple Field 1.0``, then ``Name = Value`` lines (``XRes``
and ``YRes`` required; ``XReal``/``YReal`` default 1, ``XOffset``/``YOffset`` default 0,
``Title``, ``XYUnits``, ``ZUnits``; UTF-8; LF line ends), then 1 to 4 NUL bytes so that
the data starts at a multiple of 4 bytes, then XRes*YRes little-endian float32 values,
row by row from the top. Units are written as base SI units without a prefix (m, not
nm), as Gwyddion recommends; ``si_base_unit`` converts.
"""

from __future__ import annotations

import math
import re
import struct
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from afm_lab.config.limits import INPUT_FILES
from afm_lab.errors import InputError, InputFileError

GWY_MAGIC = b"GWYP"
_SCALARS = {"b": ("<?", 1), "c": ("<c", 1), "i": ("<i", 4), "q": ("<q", 8), "d": ("<d", 8)}
_ARRAYS = {"C": np.dtype("S1"), "I": np.dtype("<i4"), "Q": np.dtype("<i8"), "D": np.dtype("<f8")}


class GwyFormatError(InputError):
    """The bytes are not a well-formed GWY file."""

    def __init__(self, detail: str, offset: int) -> None:
        super().__init__("gwy file", f"byte {offset}", "a well-formed Gwyddion GWYP file", f"{detail}, at byte {offset}")


@dataclass
class GwyObject:
    """A deserialized GWY object: its type name and its components in file order."""

    type_name: str
    components: dict = field(default_factory=dict)

    def __getitem__(self, key):
        return self.components[key]

    def get(self, key, default=None):
        return self.components.get(key, default)


class _Reader:
    def __init__(self, buf: bytes) -> None:
        self.buf = buf
        self.pos = 0
        self.depth = 0  # nesting of objects now being read (bounded: no RecursionError)

    def need(self, n: int) -> None:
        if self.pos + n > len(self.buf):
            raise GwyFormatError(f"truncated: {n} more bytes needed", self.pos)

    def cstring(self) -> str:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise GwyFormatError("unterminated string", self.pos)
        raw = self.buf[self.pos:end]
        self.pos = end + 1
        return raw.decode("utf-8", errors="replace")

    def unpack(self, fmt: str, size: int):
        self.need(size)
        (value,) = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += size
        return value

    def obj(self) -> GwyObject:
        if self.depth >= INPUT_FILES.max_gwy_depth:
            raise GwyFormatError(f"objects nested deeper than {INPUT_FILES.max_gwy_depth}", self.pos)
        name = self.cstring()
        size = self.unpack("<I", 4)
        end = self.pos + size
        if end > len(self.buf):
            raise GwyFormatError(f"object {name!r} claims {size} bytes beyond the end", self.pos)
        out = GwyObject(name)
        self.depth += 1
        while self.pos < end:
            key = self.cstring()
            self.need(1)
            kind = chr(self.buf[self.pos])
            self.pos += 1
            out.components[key] = self.value(kind, key)
        self.depth -= 1
        if self.pos != end:
            raise GwyFormatError(f"object {name!r} size mismatch", self.pos)
        return out

    def value(self, kind: str, key: str):
        if kind in _SCALARS:
            fmt, size = _SCALARS[kind]
            v = self.unpack(fmt, size)
            return v.decode("latin-1") if kind == "c" else v
        if kind == "s":
            return self.cstring()
        if kind == "o":
            return self.obj()
        if kind in _ARRAYS:
            count = self.unpack("<I", 4)
            dtype = _ARRAYS[kind]
            nbytes = count * dtype.itemsize
            self.need(nbytes)
            arr = np.frombuffer(self.buf, dtype=dtype, count=count, offset=self.pos).copy()
            self.pos += nbytes
            return arr
        if kind == "S":
            return [self.cstring() for _ in range(self.unpack("<I", 4))]
        if kind == "O":
            return [self.obj() for _ in range(self.unpack("<I", 4))]
        raise GwyFormatError(f"unknown component type {kind!r} for {key!r}", self.pos - 1)


def parse_gwy(buf: bytes) -> GwyObject:
    """Deserialize the top object of a GWY file's bytes (raises GwyFormatError)."""
    if buf[:4] != GWY_MAGIC:
        raise GwyFormatError(f"magic {buf[:4]!r}, expected {GWY_MAGIC!r}", 0)
    reader = _Reader(buf)
    reader.pos = 4
    top = reader.obj()
    return top


def _datafield_array(df: GwyObject) -> np.ndarray:
    try:
        xres, yres, data = int(df["xres"]), int(df["yres"]), df["data"]
    except (KeyError, TypeError, ValueError):
        raise GwyFormatError("GwyDataField without xres/yres/data", 0) from None
    _check_size(xres, yres)
    if not isinstance(data, np.ndarray) or data.size != xres * yres:
        raise GwyFormatError(f"GwyDataField data holds {getattr(data, 'size', '?')} values, not {xres}x{yres}", 0)
    return data.reshape(yres, xres).astype(float)


def _check_size(nx: int, ny: int) -> None:
    """InputError unless an image of ``nx`` x ``ny`` values (from a file's header) is at
    least 2 x 2 and at most ``INPUT_FILES.max_image_values`` (checked before reading it)."""
    if nx < 2 or ny < 2:
        raise InputError("image size", f"{nx}x{ny}", "at least 2 x 2 pixels")
    if nx * ny > INPUT_FILES.max_image_values:
        raise InputError("image size", f"{nx}x{ny}", f"at most {INPUT_FILES.max_image_values} values")


@dataclass(frozen=True)
class ChannelGeometry:
    """Physical size of one channel: ``x_real`` x ``y_real`` (width, height) and the
    origin in ``xy_unit``; the values' unit ``z_unit`` ("" when the file has none)."""

    x_real: float
    y_real: float
    x_offset: float = 0.0
    y_offset: float = 0.0
    xy_unit: str = ""
    z_unit: str = ""


@dataclass
class ImageSet:
    """Channels read from one file (name -> 2-D array) plus the pixel size when known.

    ``pixel_size`` / ``pixel_size_y``: the first channel's pixel width / height (they
    differ for non-square pixels); ``geometry``: every channel's real size and units
    (formats that carry them: .gwy, .gsf)."""

    path: Path
    channels: dict[str, np.ndarray]
    pixel_size: float | None = None
    pixel_unit: str = ""
    pixel_size_y: float | None = None
    z_unit: str = ""
    geometry: dict[str, ChannelGeometry] = field(default_factory=dict)

    def first(self) -> np.ndarray:
        return next(iter(self.channels.values()))

    def trace_retrace(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(trace, retrace) when the file holds both directions of one channel, else None.

        Recognized names: ``trace``/``retrace``, and ``X``/``X retrace`` style titles
        (case-insensitive, with "trace"/"forward" and "retrace"/"backward")."""
        names = list(self.channels)
        back = [n for n in names if re.search(r"retrace|backward|\bbwd\b", n, re.I)]
        for b in back:
            stem = re.sub(r"[\s_\-()\[\]]*(retrace|backward|bwd)[\s_\-()\[\]]*", " ", b, flags=re.I).strip().lower()
            for n in names:
                if n == b or n in back:
                    continue
                other = re.sub(r"[\s_\-()\[\]]*(trace|forward|fwd)[\s_\-()\[\]]*", " ", n, flags=re.I).strip().lower()
                if other == stem and self.channels[n].shape == self.channels[b].shape:
                    return self.channels[n], self.channels[b]
        return None


def _unitstr(si) -> str:
    return str(si.get("unitstr", "")) if isinstance(si, GwyObject) else ""


def _real(df: GwyObject, key: str, default: float) -> float:
    v = df.get(key)
    if v is None:
        return default
    v = float(v)
    if not math.isfinite(v) or (key in ("xreal", "yreal") and v <= 0):
        raise GwyFormatError(f"GwyDataField {key} = {v!r}", 0)
    return v


def _read_gwy(p: Path, buf: bytes) -> ImageSet:
    top = parse_gwy(buf)
    channels: dict[str, np.ndarray] = {}
    geometry: dict[str, ChannelGeometry] = {}
    keys = sorted((k for k in top.components if re.fullmatch(r"/\d+/data", k)), key=lambda k: int(k.split("/")[1]))
    for key in keys:
        df = top[key]
        if not isinstance(df, GwyObject) or df.type_name != "GwyDataField":
            continue
        title = str(top.get(key + "/title", f"channel {key.split('/')[1]}"))
        channels[title] = _check2d(_datafield_array(df), p)
        # Gwyddion's defaults for a field without them: 1 x 1 in no unit.
        geometry[title] = ChannelGeometry(_real(df, "xreal", 1.0), _real(df, "yreal", 1.0), _real(df, "xoff", 0.0),
                                          _real(df, "yoff", 0.0), _unitstr(df.get("si_unit_xy")),
                                          _unitstr(df.get("si_unit_z")))
    if not channels:
        raise InputError("gwy file", str(p), "a Gwyddion file with at least one GwyDataField channel (/N/data)",
                         "none found")
    return _with_geometry(ImageSet(p, channels), geometry)


def _with_geometry(img: ImageSet, geometry: dict[str, ChannelGeometry]) -> ImageSet:
    img.geometry = geometry
    first = next(iter(img.channels))
    g = geometry[first]
    ny, nx = img.channels[first].shape
    img.pixel_size, img.pixel_size_y = g.x_real / nx, g.y_real / ny
    img.pixel_unit, img.z_unit = g.xy_unit, g.z_unit
    return img


GSF_MAGIC = b"Gwyddion Simple Field 1.0\n"
#: SI prefixes ``si_base_unit`` strips (u and the micro sign both mean 1e-6).
SI_PREFIXES = {"f": 1e-15, "p": 1e-12, "n": 1e-9, "u": 1e-6, "\u00b5": 1e-6, "\u03bc": 1e-6, "m": 1e-3,
               "k": 1e3, "M": 1e6, "G": 1e9}
#: Base units a prefix may be stripped from (anything else is passed through unchanged).
SI_BASE_UNITS = ("m", "V", "A", "N", "Hz", "s", "W", "F", "rad")


def si_base_unit(unit: str) -> tuple[str, float]:
    """(base unit, factor): "nm" -> ("m", 1e-9), "mV" -> ("V", 1e-3), "m" -> ("m", 1.0);
    unknown units are returned unchanged with factor 1 (values in ``unit`` times the
    factor are in the base unit)."""
    u = str(unit or "").strip()
    if u in SI_BASE_UNITS or len(u) < 2:
        return u, 1.0
    if u[0] in SI_PREFIXES and u[1:] in SI_BASE_UNITS:
        return u[1:], SI_PREFIXES[u[0]]
    return u, 1.0


def gsf_bytes(data, x_real: float | None = None, y_real: float | None = None, x_offset: float = 0.0,
              y_offset: float = 0.0, xy_units: str = "", z_units: str = "", title: str = "") -> bytes:
    """The bytes of a GSF file holding ``data`` (2-D, rows from the top) as float32.
    ``x_real``/``y_real``: width/height in ``xy_units`` (default: one per pixel). Raises
    InputError for non-2-D or non-finite data, or a size that is not > 0."""
    arr = np.asarray(data, dtype=float)
    if arr.ndim != 2 or min(arr.shape) < 1 or not np.all(np.isfinite(arr)):
        raise InputError("gsf data", getattr(arr, "shape", None), "a finite 2-D array")
    ny, nx = arr.shape
    x_real = float(nx if x_real is None else x_real)
    y_real = float(ny if y_real is None else y_real)
    for name, v in (("x_real", x_real), ("y_real", y_real)):
        if not (v > 0 and math.isfinite(v)):
            raise InputError(name, v, "> 0")
    fields = [("XRes", str(nx)), ("YRes", str(ny)), ("XReal", repr(x_real)), ("YReal", repr(y_real)),
              ("XOffset", repr(float(x_offset))), ("YOffset", repr(float(y_offset)))]
    for name, text in (("Title", title), ("XYUnits", xy_units), ("ZUnits", z_units)):
        text = " ".join(str(text or "").split())  # one line, no NUL
        if text:
            fields.append((name, text.replace("\0", "")))
    header = GSF_MAGIC + "".join(f"{k} = {v}\n" for k, v in fields).encode("utf-8")
    header += b"\0" * (4 - len(header) % 4)  # 1..4 NULs: the data starts at a multiple of 4
    return header + arr.astype("<f4").tobytes()


def parse_gsf(buf: bytes, where: str = "gsf file") -> tuple[np.ndarray, ChannelGeometry, str]:
    """(data as float64, geometry, title) of the bytes of a GSF file; InputError when malformed."""
    if not buf.startswith(GSF_MAGIC):
        raise InputError(where, "", "a file starting with 'Gwyddion Simple Field 1.0'",
                         f"it starts with {buf[:16]!r}" if buf else "it is empty")
    end = buf.find(b"\0", len(GSF_MAGIC))
    if end < 0:
        raise InputError(where, "", "a header ended by NUL padding", "no NUL byte")
    head: dict[str, str] = {}
    for line in buf[len(GSF_MAGIC):end].decode("utf-8", errors="replace").split("\n"):
        if "=" in line:
            k, v = line.split("=", 1)
            head[k.strip()] = v.strip()
    start = (end // 4 + 1) * 4
    try:
        nx, ny = int(head["XRes"]), int(head["YRes"])
        geom = ChannelGeometry(float(head.get("XReal", 1.0)), float(head.get("YReal", 1.0)),
                               float(head.get("XOffset", 0.0)), float(head.get("YOffset", 0.0)),
                               head.get("XYUnits", ""), head.get("ZUnits", ""))
    except (KeyError, ValueError) as exc:
        raise InputError(where, "", "XRes, YRes (integers) and numeric XReal/YReal/offsets", f"bad or missing {exc}") from None
    _check_size(nx, ny)
    if len(buf) - start != 4 * nx * ny or buf[end:start].strip(b"\0"):
        raise InputError(where, f"{len(buf) - start} data bytes",
                         f"{4 * nx * ny} bytes of {nx}x{ny} float32 after the padding")
    data = np.frombuffer(buf, dtype="<f4", count=nx * ny, offset=start).reshape(ny, nx).astype(np.float64)
    return data, geom, head.get("Title", "")


def _read_gsf(p: Path, buf: bytes) -> ImageSet:
    data, geom, title = parse_gsf(buf, str(p))
    name = title or "image"
    return _with_geometry(ImageSet(p, {name: _check2d(data, p)}), {name: geom})


#: What each extension's file must be (the "needs ..." of the one-line error).
EXPECTED = {".gwy": "a Gwyddion .gwy file", ".gsf": "a Gwyddion Simple Field .gsf file",
            ".npy": "a NumPy .npy file of a 2-D numeric array", ".npz": "a NumPy .npz file of 2-D numeric arrays"}


def load_image(path: str | Path, field: str = "file") -> ImageSet:
    """Read an image file by extension: ``.gwy``; ``.gsf``; ``.npy`` (one 2-D array; a 3-D stack is
    refused); ``.npz`` (each 2-D array a channel); ``.png``/``.jpg``/... pictures
    (converted to grey like MATLAB's ``rgb2gray``); anything else as a whitespace/
    comma separated text matrix (``#`` comments allowed, e.g. Gwyddion ASCII export).

    ``field`` names the option the path came from. Raises InputFileError (one line
    naming ``field``, the path, what was expected and what was found) for a missing,
    unreadable, corrupt, truncated or non-2-D file, or one larger than
    ``INPUT_FILES`` allows (checked from the header before the data is read)."""
    p = Path(path)
    ext = p.suffix.lower()
    expected = EXPECTED.get(ext, "a picture" if ext in RASTER_EXTENSIONS else "a text matrix of numbers")
    InputFileError.check_path(p, field, expected)
    try:
        return _load(p, ext)
    except InputFileError:
        raise
    except InputError as exc:  # a check of the contents: keep what it expected and found
        found = exc.detail or (f"{exc.field} {exc.value}" if exc.value not in ("", str(p)) else "")
        raise InputFileError(field, p, exc.limit or expected, found) from None
    except (OSError, ValueError, EOFError, SyntaxError, KeyError, MemoryError, RecursionError,
            struct.error, zipfile.BadZipFile) as exc:
        raise InputFileError.from_error(field, p, expected, exc) from None


def _load(p: Path, ext: str) -> ImageSet:
    if ext in (".gwy", ".gsf"):
        buf = InputFileError.read_bytes(p, "file", EXPECTED[ext], INPUT_FILES.max_file_bytes)
        return _read_gwy(p, buf) if ext == ".gwy" else _read_gsf(p, buf)
    if ext == ".npy":
        with p.open("rb") as fh:
            _check_npy_header(fh)
        arr = np.load(p, allow_pickle=False)
        if arr.ndim != 2:  # a stack is ambiguous (which layer is the image?): one image per .npy
            raise InputError("image file", str(p), "a 2-D array (trace and retrace: an .npz with arrays trace "
                             "and retrace, or --retrace FILE)", f"got shape {arr.shape}")
        return ImageSet(p, {"image": _check2d(arr, p)})
    if ext in RASTER_EXTENSIONS:
        return ImageSet(p, {"image": _read_raster(p)})
    if ext == ".npz":
        with zipfile.ZipFile(p) as zf:  # each member's header is checked before its data is read
            for info in zf.infolist():
                with zf.open(info) as fh:
                    _check_npy_header(fh)
        with np.load(p, allow_pickle=False) as z:
            chans = {k: _check2d(z[k], p) for k in z.files}
        if not chans:
            raise InputError("image file", str(p), "at least one 2-D array", "the archive is empty")
        return ImageSet(p, chans)
    if p.stat().st_size > INPUT_FILES.max_file_bytes:
        raise InputError("image file", str(p), f"at most {INPUT_FILES.max_file_bytes} bytes",
                         f"{p.stat().st_size} bytes")
    return ImageSet(p, {"image": _check2d(_load_text(p), p)})


def _check_npy_header(fh) -> None:
    """InputError unless the .npy header at ``fh`` describes a numeric array of at most
    ``INPUT_FILES.max_image_values`` values (object arrays are never unpickled)."""
    version = np.lib.format.read_magic(fh)
    shape, _fortran, dtype = (np.lib.format.read_array_header_1_0(fh) if version == (1, 0)
                              else np.lib.format.read_array_header_2_0(fh))
    if dtype.kind not in "biuf":
        raise InputError("image file", "", "numeric values (no objects, strings or records)", f"dtype {dtype}")
    n = math.prod(shape)
    if n > 2 * INPUT_FILES.max_image_values:  # two layers: trace and retrace
        raise InputError("image file", "", f"at most {INPUT_FILES.max_image_values} values per image",
                         f"shape {shape}")


#: Screenshots / exported pictures (the thesis's B.3 read a JPEG): converted to grey.
RASTER_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
#: MATLAB ``rgb2gray`` weights (ITU-R BT.601 luma).
RGB_TO_GRAY = (0.2989, 0.5870, 0.1140)


def _read_raster(p: Path) -> np.ndarray:
    from matplotlib import image as mpimg  # matplotlib reads pictures via Pillow
    from PIL import Image

    with Image.open(p) as im:  # the header only: the size is checked before decoding
        nx, ny = im.size
    _check_size(nx, ny)
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        arr = np.asarray(mpimg.imread(p), dtype=float)
    if arr.ndim == 3:
        arr = arr[..., :3] @ np.asarray(RGB_TO_GRAY)
    if arr.max() <= 1.0 and p.suffix.lower() == ".png":
        arr = arr * 255.0  # PNGs come back as 0..1 floats; B.3 works on 0..255 grey levels
    return _check2d(arr, p)


def _load_text(p: Path) -> np.ndarray:
    text = p.read_text(errors="strict")
    delim = "," if "," in text else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return np.loadtxt(p, delimiter=delim, comments="#", ndmin=2)


def _check2d(arr: np.ndarray, p: Path) -> np.ndarray:
    a = np.asarray(arr)
    if a.dtype.kind not in "biuf":
        raise InputError("image file", str(p), "a numeric 2-D matrix of at least 2 x 2", f"values of type {a.dtype}")
    if a.ndim != 2 or min(a.shape) < 2:
        raise InputError("image file", str(p), "a numeric 2-D matrix of at least 2 x 2", f"got shape {a.shape}")
    a = a.astype(float)
    if not np.all(np.isfinite(a)):
        raise InputError("image file", str(p), "finite values only", f"{int(np.sum(~np.isfinite(a)))} NaN/inf values")
    return a
