"""File formats of the stereo benchmarks (the scales and conventions: docs/programs.md).

PFM (:func:`read_pfm`, :func:`write_pfm`), KITTI 16-bit disparity PNGs (:func:`read_kitti_disp`,
:func:`write_kitti_disp`), images through Pillow (:func:`read_image`, :func:`write_image`) and
DAPE edge PNGs (:func:`read_edge_png`). Every writer goes through :func:`atomic_write`; every reader
raises :class:`FileNotFoundError` for a missing file and :class:`ValueError` for a corrupt one, both naming the path.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable, Union

import numpy as np

PathLike = Union[str, os.PathLike]

__all__ = [
    "atomic_write",
    "remove_stale_temporaries",
    "file_identity",
    "read_pfm",
    "write_pfm",
    "read_kitti_disp",
    "write_kitti_disp",
    "read_image",
    "write_image",
    "read_png_raw",
    "read_edge_png",
]


def _require_file(path: PathLike) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    return path


def _pil():
    try:
        from PIL import Image
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading and writing images needs Pillow: pip install 'stepreg[data]' "
            "(or pip install Pillow)"
        ) from exc
    return Image


# ".<final name>.stepreg-<8 random characters>.tmp": what tempfile.mkstemp makes with our prefix and
# suffix, and a name no other program makes (a stale-temporary sweep removes only these)
_TEMPORARY = re.compile(r"^\..+\.stepreg-[A-Za-z0-9_]{8}\.tmp$")


def file_identity(path: PathLike) -> tuple:
    """What makes two paths one file, whatever they are called: the device and inode of the file
    (symlinks followed), or of its nearest existing folder followed by the rest of the path. Paths
    through symlinks, ``..``, hard links and bind mounts of one file or folder compare equal."""
    p = Path(os.path.abspath(os.fspath(path)))
    for folder in (p, *p.parents):
        with contextlib.suppress(OSError):
            st = os.stat(folder)
            return (st.st_dev, st.st_ino, *p.relative_to(folder).parts)
    return (p.anchor, *p.relative_to(p.anchor).parts)


def atomic_write(path: PathLike, data: Union[bytes, str, Callable[[BinaryIO], None]]) -> Path:
    """Write a file so that it is either complete or absent under its final name; returns ``path``.

    ``data`` is the content (``bytes``, or ``str`` written as UTF-8) or a callable that writes it
    into the binary file object it is given (``np.save``, ``torch.save``, Pillow's ``Image.save``
    with an explicit ``format``). It goes to ``.<name>.stepreg-<random>.tmp`` in the destination
    folder, is fsynced, gets the permissions a plain ``open()`` would give and is renamed over
    ``path``. On any error (a full disk, Ctrl-C) the temporary file is removed and the error
    re-raised, so ``path`` keeps its previous content; a failed write surfaces as ``OSError``
    naming ``path`` even where the writer reports it otherwise (``torch.save``: ``RuntimeError``).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> folder = Path(tempfile.mkdtemp())
        >>> atomic_write(folder / "note.txt", "done").read_text()
        'done'
        >>> [p.name for p in folder.iterdir()]                  # no temporary left behind
        ['note.txt']
    """
    path = Path(path)
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not callable(data) and not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"data must be bytes, str or a callable, got {type(data).__name__}")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.stepreg-", suffix=".tmp", dir=path.parent)
    f = os.fdopen(fd, "wb")
    try:
        try:
            if callable(data):
                watched = _Watched(f)
                try:
                    data(watched)
                except Exception as exc:  # a failed write re-raised as that OSError whatever the writer made of it
                    if watched.error is None or isinstance(exc, OSError):
                        raise
                    raise watched.error from exc
            else:
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
            f.close()
        except OSError as exc:
            if exc.filename is None and exc.errno is not None:  # name the file asked for, not the temporary
                raise OSError(exc.errno, exc.strerror, str(path)) from exc
            raise
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # the mode open() would give a new file
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):  # closes the descriptor even when the unwritten rest fails again
            f.close()
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename durable too (best effort)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return path


class _Watched:
    """A binary file as a writer sees it, remembering the first ``OSError`` of its writes."""

    def __init__(self, file: BinaryIO):
        self._file, self.error = file, None

    def __getattr__(self, name: str):  # write, writelines and flush watched; seek, tell, fileno, ... as they are
        method = getattr(self._file, name)
        if name not in ("write", "writelines", "flush"):
            return method

        def watched(*args):
            try:
                return method(*args)
            except OSError as exc:
                self.error = self.error or exc
                raise
        return watched


def remove_stale_temporaries(folder: PathLike) -> int:
    """Delete the temporary files a killed :func:`atomic_write` left in ``folder`` (not below it):
    only names this package makes (``.<name>.stepreg-<8 characters>.tmp``), never another program's.
    Call it only while no other process writes there (e.g. holding the folder's lock); returns how
    many were removed."""
    removed = 0
    with contextlib.suppress(OSError):
        for entry in os.scandir(folder):
            if entry.is_file(follow_symlinks=False) and _TEMPORARY.match(entry.name):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)
                    removed += 1
    return removed


# the magic, width, height and scale separated by whitespace, then the one whitespace character that
# ends the scale field, "\r\n" counting as one (as the upstream readers' readline() does)
_PFM_HEADER = re.compile(rb"\s*(\S+)\s+(\S+)\s+(\S+)\s+(\S+)(\r\n|\s)")


def _pfm_header(buf: bytes, path: Path):
    """Parse the PFM header; returns (channels, width, height, scale, data_offset)."""
    m = _PFM_HEADER.match(buf)
    magic = m[1] if m else (buf[:16].split() or [b""])[0]
    if magic not in (b"PF", b"Pf"):
        raise ValueError(f"not a PFM file (magic {magic[:8]!r}): {path}")
    if m is None:
        raise ValueError(f"malformed PFM header in {path}")
    try:
        width, height, scale = int(m[2]), int(m[3]), float(m[4])
    except ValueError:
        raise ValueError(f"malformed PFM header in {path}") from None
    if width <= 0 or height <= 0 or scale == 0 or not np.isfinite(scale):
        raise ValueError(f"malformed PFM header in {path}")
    return (3 if magic == b"PF" else 1), width, height, scale, m.end()


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM file as ``float32`` ``[H, W]`` (``Pf``) or ``[H, W, 3]`` (``PF``), rows top-down.

    Either endianness (the sign of the scale field); its magnitude is not applied (it is 1 in
    all benchmark files). Like the upstream readers, header lines may end with ``\\n`` or
    ``\\r\\n`` and bytes after the ``width * height * channels`` floats are ignored; fewer data bytes
    than the header announces (a truncated file) are a ``ValueError``.

    Example:
        >>> import tempfile
        >>> import numpy as np
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "disp.pfm"
        >>> disp = np.arange(6, dtype=np.float32).reshape(2, 3)
        >>> write_pfm(path, disp)
        >>> back = read_pfm(path)
        >>> back.dtype, back.shape, bool((back == disp).all())
        (dtype('float32'), (2, 3), True)
    """
    path = _require_file(path)
    buf = path.read_bytes()
    channels, width, height, scale, offset = _pfm_header(buf, path)
    count = width * height * channels
    if len(buf) - offset < 4 * count:
        raise ValueError(
            f"truncated PFM file {path}: expected {4 * count} data bytes for "
            f"{width}x{height}x{channels}, found {len(buf) - offset}"
        )
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    data = np.frombuffer(buf, dtype=dtype, count=count, offset=offset)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.flipud(data.reshape(shape)).astype(np.float32)  # native order copy


def write_pfm(path: PathLike, array) -> None:
    """Write ``array`` ([H, W] or [H, W, 3], top-down) as a little-endian PFM (scale ``-1``)."""
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim not in (2, 3) or arr.shape[2:] not in ((), (3,)):
        raise ValueError(f"write_pfm expects [H,W] or [H,W,3], got shape {arr.shape}")
    header = (b"PF" if arr.ndim == 3 else b"Pf") + f"\n{arr.shape[1]} {arr.shape[0]}\n-1.0\n".encode()
    atomic_write(path, header + np.ascontiguousarray(np.flipud(arr)).astype("<f4").tobytes())



def _open_image(path: PathLike):
    path = _require_file(path)
    Image = _pil()
    try:
        img = Image.open(path)
        img.load()
    except Exception as exc:  # PIL raises UnidentifiedImageError / OSError / SyntaxError
        raise ValueError(f"cannot decode image {path}: {exc}") from exc
    return img


def read_png_raw(path: PathLike) -> np.ndarray:
    """Read a single-channel PNG without any conversion (uint8 or uint16 [H, W]).

    Multi-channel files are reduced to their first channel.
    """
    img = _open_image(path)
    arr = np.array(img)
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.dtype not in (np.uint8, np.uint16):
        # some Pillow versions decode 16-bit PNGs to mode "I" (int32)
        if arr.dtype.kind in "iu" and arr.size and (arr.min() < 0 or arr.max() > 65535):
            raise ValueError(f"unexpected pixel values in {path}")
        arr = arr.astype(np.uint16)
    return arr


def _as_8bit(arr: np.ndarray, path: Path, what: str) -> np.ndarray:
    """The pixel values on :func:`read_image`'s 0..255 scale, or a ValueError naming the file and ``what`` it is."""
    kind = arr.dtype.kind
    finite = arr[np.isfinite(arr)] if kind == "f" else arr
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
    if kind == "f" and finite.size != arr.size:
        raise ValueError(f"{path} is {what} with non-finite values: images must be finite")
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.uint16 or what.startswith("a 16-bit"):
        if lo < 0 or hi > 65535:
            raise ValueError(f"{path} is {what} with values in [{lo:g}, {hi:g}], outside 16 bits")
        if 0 < hi <= 255:  # v >> 8 would make it black: 8-bit values in a 16-bit file have no known scale
            raise ValueError(f"{path} is {what} whose values all fit 8 bits ([{lo:g}, {hi:g}]): its scale is "
                             f"ambiguous (16-bit values would read as black); save it as an 8-bit image")
        return (arr.astype(np.uint32) >> 8).astype(np.uint8)
    if kind in "iu":  # 32-bit integers (TIFF mode "I"): only 8-bit values have a known scale
        if lo < 0 or hi > 255:
            raise ValueError(f"{path} is {what} with values in [{lo:g}, {hi:g}]: its scale is unknown; "
                             f"save it as an 8- or 16-bit image")
        return arr.astype(np.uint8)
    if kind == "f":
        if lo < 0 or hi > 255:
            raise ValueError(f"{path} is {what} with values in [{lo:g}, {hi:g}]: float images must lie in "
                             f"[0, 1] or [0, 255]")
        scale = 255.0 if hi <= 1.0 else 1.0
        return np.clip(np.round(arr.astype(np.float64) * scale), 0, 255).astype(np.uint8)
    raise ValueError(f"{path} is {what} ({arr.dtype}): not an image type stepreg reads")


# what read_image calls the Pillow modes it reads as they are
_IMAGE_MODES = {"I": "a 32-bit integer image", "F": "a 32-bit float image", "RGB": "an 8-bit image",
                "L": "an 8-bit image"}


def read_image(path: PathLike) -> np.ndarray:
    """Read a PNG, TIFF, JPEG, BMP (Pillow) or PFM image as ``uint8 [H, W, 3]``, on one scale whatever
    the file stores (the rules: docs/programs.md, "Datasets"); a scale that is not known (float values
    outside [0, 255], non-finite values, wider integers, a 16-bit gray file whose values all fit 8
    bits) is a ``ValueError`` naming the file and its data type.

    Example:
        >>> import tempfile
        >>> import numpy as np
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "gray.png"
        >>> write_image(path, np.full((4, 5), 7, dtype=np.uint8))     # grayscale in
        >>> image = read_image(path)
        >>> image.dtype, image.shape, int(image.max())                # three channels out
        (dtype('uint8'), (4, 5, 3), 7)
    """
    path = _require_file(path)
    with open(path, "rb") as f:
        magic = f.read(2)
    if magic in (b"PF", b"Pf"):
        arr, what = read_pfm(path), "a float PFM image"
    else:
        img = _open_image(path)
        fmt = _png_format(path) if img.format == "PNG" else None
        if img.mode in ("I;16", "I;16B", "I;16L", "I;16N") or (fmt is not None and fmt[0] == 16 and img.mode == "I"):
            arr, what = np.array(img), "a 16-bit grayscale image"
        elif img.mode in _IMAGE_MODES:
            arr, what = np.array(img), _IMAGE_MODES[img.mode]
        else:  # palette, RGBA, LA, CMYK, bilevel, ...: Pillow's 8-bit RGB
            arr, what = np.array(img.convert("RGB")), "an 8-bit image"
    arr = _as_8bit(np.asarray(arr), path, what)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    return np.ascontiguousarray(arr[..., :3], dtype=np.uint8)


def write_image(path: PathLike, array) -> None:
    """Write ``uint8`` ``[H, W]`` or ``[H, W, 3]`` (or ``uint16 [H, W]``) with Pillow,
    atomically (:func:`atomic_write`); the format follows the file's extension.

    Float input is rounded and clipped to 0..255.
    """
    Image = _pil()
    arr = np.asarray(array)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.dtype != np.uint16:
        arr = np.clip(np.round(arr), 0, 255).astype(np.uint8)
    elif arr.ndim != 2:
        raise ValueError("16-bit images must be single-channel")
    path = Path(path)
    fmt = Image.registered_extensions().get(path.suffix.lower())
    if fmt is None:
        raise ValueError(f"cannot tell an image format from the extension of {path} (e.g. .png)")
    image = Image.fromarray(np.ascontiguousarray(arr))
    atomic_write(path, lambda f: image.save(f, format=fmt))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_COLOUR_TYPES = {0: "grayscale", 2: "RGB", 3: "palette (indexed-colour)", 4: "grayscale+alpha", 6: "RGBA"}


def _png_format(path: Path):
    """``(bit_depth, colour_type)`` from a PNG's IHDR chunk, or None if the file
    is not a PNG. Read from the raw bytes: Pillow down-converts e.g. 48-bit RGB
    to 8-bit ``"RGB"``, which hides what the file holds."""
    with open(path, "rb") as f:
        head = f.read(26)
    if not head.startswith(_PNG_SIGNATURE):
        return None
    if len(head) < 26 or head[12:16] != b"IHDR":
        raise ValueError(f"corrupt PNG file {path}: no IHDR chunk after the signature")
    return head[24], head[25]


def read_kitti_disp(path: PathLike):
    """Read a KITTI 16-bit disparity PNG; returns ``(disp float32 [H,W], valid bool [H,W])``.

    ``disp = value / 256``; ``value == 0`` marks pixels without ground truth
    (their disparity is returned as 0). A file that is not a single-channel 16-bit image is a
    ``ValueError``; for a PNG the message says what it is instead (e.g. "a 16-bit-per-channel RGB PNG").

    Example:
        >>> import tempfile
        >>> import numpy as np
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "000000_10.png"
        >>> write_kitti_disp(path, np.array([[1.5, 0.0], [np.nan, 200.25]], dtype=np.float32))
        >>> disp, valid = read_kitti_disp(path)
        >>> disp                                                 # 0 and NaN are stored as "no ground truth"
        array([[  1.5 ,   0.  ],
               [  0.  , 200.25]], dtype=float32)
        >>> valid
        array([[ True, False],
               [False,  True]])
    """
    path = _require_file(path)
    fmt = _png_format(path)
    if fmt is not None and fmt != (16, 0):
        depth, colour = fmt
        kind = _PNG_COLOUR_TYPES.get(colour, f"colour type {colour}")
        raise ValueError(
            f"{path} is {'an' if depth == 8 else 'a'} {depth}-bit{'' if colour in (0, 3) else '-per-channel'} "
            f"{kind} PNG; KITTI disparity maps are single-channel 16-bit PNGs "
            f"(value = disparity * 256, 0 = no ground truth): write them with write_kitti_disp"
        )
    raw = read_png_raw(path)
    if raw.dtype != np.uint16:
        raise ValueError(f"KITTI disparity maps must be single-channel 16-bit, got {raw.dtype}: {path}")
    return raw.astype(np.float32) / 256.0, raw > 0


def write_kitti_disp(path: PathLike, disp, valid=None) -> None:
    """Write ``disp`` ([H, W], pixels) as a KITTI 16-bit PNG.

    Pixels outside ``valid`` (default: finite and > 0) are stored as 0.  Valid
    disparities are rounded to 1/256 px and clipped to ``[1/256, 255.996]`` so
    that a valid pixel never turns into the invalid code 0.
    """
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"write_kitti_disp expects [H,W], got shape {d.shape}")
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).reshape(d.shape)
    vals = np.clip(np.round(np.where(ok, d, 0.0) * 256.0), 1, 65535)
    write_image(path, np.where(ok, vals, 0).astype(np.uint16))


def read_edge_png(path: PathLike) -> np.ndarray:
    """Read a DAPE edge pseudo-label PNG as ``float32 [H, W]`` in ``[0, 1]``.

    8-bit files are divided by 255, 16-bit files by 65535.
    """
    raw = read_png_raw(path)
    return raw.astype(np.float32) / (255.0 if raw.dtype == np.uint8 else 65535.0)
