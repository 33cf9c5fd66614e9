"""The true scalar field psi of the world (docs/design.md section 2, "World").

The reference environments are 500 x 500 px images of 2-D Perlin noise made with the ``noise``
package's ``pnoise2`` (its C extension ``_perlin.c``), min-max normalised to 0..255 grey levels
and stretched over the D x D world. ``perlin_noise2`` re-implements ``pnoise2`` vectorised over
numpy arrays, in float32 as the C code computes, so that the fields can be regenerated exactly
without the unmaintained C extension.

Orientation conventions used throughout:

* ``perlin_field(...)[i, j] = pnoise2(i / scale, j / scale)``: the image row index ``i`` is the
  noise ``x`` argument and the column index ``j`` the noise ``y`` argument, as in the reference
  code ``img[i][j] = pnoise2(i / scale, j / scale, ...)``.
* In the world an image is indexed ``image[y_px, x_px]`` (row = world y, column = world x), and
  cell ``(r, c)`` of side ``cell_m`` covers y in ``[r * cell_m, (r + 1) * cell_m)`` and x in
  ``[c * cell_m, (c + 1) * cell_m)``.
"""

from __future__ import annotations

import functools

from pathlib import Path

import numpy as np

__all__ = [
    "FieldError",
    "cell_values",
    "load_field",
    "perlin_field",
    "perlin_noise2",
    "pixel_size_m",
]


class FieldError(ValueError):
    """A field file or field array that cannot be used as the true field psi."""


# Ken Perlin's permutation, as in the noise package's _noise.h (which stores it twice, 512 long).
_PERM = np.array(
    [
        151, 160, 137, 91, 90, 15, 131, 13, 201, 95, 96, 53, 194, 233, 7, 225,
        140, 36, 103, 30, 69, 142, 8, 99, 37, 240, 21, 10, 23, 190, 6, 148,
        247, 120, 234, 75, 0, 26, 197, 62, 94, 252, 219, 203, 117, 35, 11, 32,
        57, 177, 33, 88, 237, 149, 56, 87, 174, 20, 125, 136, 171, 168, 68, 175,
        74, 165, 71, 134, 139, 48, 27, 166, 77, 146, 158, 231, 83, 111, 229, 122,
        60, 211, 133, 230, 220, 105, 92, 41, 55, 46, 245, 40, 244, 102, 143, 54,
        65, 25, 63, 161, 1, 216, 80, 73, 209, 76, 132, 187, 208, 89, 18, 169,
        200, 196, 135, 130, 116, 188, 159, 86, 164, 100, 109, 198, 173, 186, 3, 64,
        52, 217, 226, 250, 124, 123, 5, 202, 38, 147, 118, 126, 255, 82, 85, 212,
        207, 206, 59, 227, 47, 16, 58, 17, 182, 189, 28, 42, 223, 183, 170, 213,
        119, 248, 152, 2, 44, 154, 163, 70, 221, 153, 101, 155, 167, 43, 172, 9,
        129, 22, 39, 253, 19, 98, 108, 110, 79, 113, 224, 232, 178, 185, 112, 104,
        218, 246, 97, 228, 251, 34, 242, 193, 238, 210, 144, 12, 191, 179, 162, 241,
        81, 51, 145, 235, 249, 14, 239, 107, 49, 192, 214, 31, 181, 199, 106, 157,
        184, 84, 204, 176, 115, 121, 50, 45, 127, 4, 150, 254, 138, 236, 205, 93,
        222, 114, 67, 29, 24, 72, 243, 141, 128, 195, 78, 66, 215, 61, 156, 180,
    ],
    dtype=np.int64,
)

# The x and y components of the C code's GRAD3 table (its z column is unused in 2-D).
_GRAD2 = np.array(
    [
        [1, 1], [-1, 1], [1, -1], [-1, -1],
        [1, 0], [-1, 0], [1, 0], [-1, 0],
        [0, 1], [0, -1], [0, 1], [0, -1],
        [1, 0], [-1, 0], [0, -1], [0, 1],
    ],
    dtype=np.float32,
)

_F32 = np.float32


def _perm(index: np.ndarray) -> np.ndarray:
    """PERM[index] of the C code's doubled table, extended periodically past its 512 entries.

    Within the table this is exactly the C lookup. The C code indexes past the table when a
    lattice index plus ``base`` plus a permutation value reaches 512 (a large ``base``, or a
    positive ``base`` with lattice indices near 255, e.g. negative coordinates): it then reads
    whatever memory follows, which no implementation can reproduce. For the reference fields
    (coordinates below 50) this happens only for ``base`` above about 200.
    """
    return _PERM[index & 255]


def _grad2(hash_value: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    gradient = _GRAD2[hash_value & 15]
    return x * gradient[..., 0] + y * gradient[..., 1]


def _lerp(t: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a + t * (b - a)


def _fade(t: np.ndarray) -> np.ndarray:
    return t * t * t * (t * (t * _F32(6) - _F32(15)) + _F32(10))


def _lattice(coord: np.ndarray, repeat: np.float32, base: int) -> tuple[np.ndarray, np.ndarray]:
    """Lattice indices of the cell corner and its successor, wrapped as the C code does."""
    low = np.floor(np.fmod(coord, repeat)).astype(np.int64)
    high = np.fmod((low + 1).astype(np.float32), repeat).astype(np.int64)
    return (low & 255) + base, (high & 255) + base


def _noise2(
    x: np.ndarray, y: np.ndarray, repeatx: np.float32, repeaty: np.float32, base: int
) -> np.ndarray:
    """One octave: ``noise2`` of ``_perlin.c`` (float32 arithmetic, broadcasting x against y)."""
    i, ii = _lattice(x, repeatx, base)
    j, jj = _lattice(y, repeaty, base)
    x = x - np.floor(x)
    y = y - np.floor(y)
    fx = _fade(x)
    fy = _fade(y)
    a = _perm(i)
    b = _perm(ii)
    one = _F32(1)
    return _lerp(
        fy,
        _lerp(fx, _grad2(_perm(_perm(a + j)), x, y), _grad2(_perm(_perm(b + j)), x - one, y)),
        _lerp(
            fx,
            _grad2(_perm(_perm(a + jj)), x, y - one),
            _grad2(_perm(_perm(b + jj)), x - one, y - one),
        ),
    )


def perlin_noise2(
    x,
    y,
    octaves: int = 1,
    persistence: float = 0.5,
    lacunarity: float = 2.0,
    repeatx: float = 1024,
    repeaty: float = 1024,
    base: int = 0,
) -> np.ndarray:
    """Vectorised ``noise.pnoise2``: fractal sum of ``octaves`` improved-Perlin octaves.

    ``x`` and ``y`` broadcast against each other (pass a column and a row for an image). As in
    the C code every input and intermediate is float32; octave k is evaluated at frequency
    lacunarity**k with amplitude persistence**k and repeat periods ``repeat * frequency``
    (kept as floats, not truncated), and the sum is divided by the total amplitude. Returns
    float64 (the C code widens its float32 result to a Python float).
    """
    if int(octaves) != octaves or octaves < 1:
        raise ValueError(f"octaves must be a positive integer, got {octaves!r}")
    x = np.asarray(x, dtype=np.float32)
    y = np.asarray(y, dtype=np.float32)
    freq, amp, max_amp = _F32(1), _F32(1), _F32(0)
    total = np.zeros(np.broadcast_shapes(x.shape, y.shape), dtype=np.float32)
    for _ in range(int(octaves)):
        total += (
            _noise2(x * freq, y * freq, _F32(repeatx) * freq, _F32(repeaty) * freq, int(base))
            * amp
        )
        max_amp += amp
        freq *= _F32(lacunarity)
        amp *= _F32(persistence)
    return (total / max_amp).astype(np.float64)


@functools.lru_cache(maxsize=8)
def perlin_field(
    field_index: int,
    octaves: int,
    size_px: int = 500,
    scale: float = 200.0,
    persistence: float = 0.5,
    lacunarity: float = 2.1,
    repeat: float = 500,
) -> np.ndarray:
    """Reference environment ``field_index``: float64 (size_px, size_px) grey image in [0, 1].

    Pixel ``[i, j]`` is ``pnoise2(i / scale, j / scale, ..., base=field_index)``; the image is
    then min-max normalised and truncated to integer grey levels as the reference code
    ``((v - v.min()) / (v.max() - v.min()) * 255).astype(np.uint8)`` does (so only the maximum
    reaches 255), and divided by 255.

    Made once per process and read-only: a sweep's worker runs many runs on the same few
    fields, and a run's host and recorder each build the world.
    """
    coords = np.arange(size_px) / scale
    raw = perlin_noise2(
        coords[:, None], coords[None, :], octaves, persistence, lacunarity, repeat, repeat,
        field_index,
    )
    low, high = raw.min(), raw.max()
    if not high > low:
        raise ValueError(f"a {size_px} px Perlin image is constant; it cannot be normalised")
    grey = ((raw - low) / (high - low) * 255).astype(np.uint8)
    image = grey / 255.0
    image.flags.writeable = False
    return image


_SUFFIXES = (".npy", ".png")
_PNG_MODES = ("1", "L", "LA", "P", "RGB", "RGBA")


def _load_npy(path: Path) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise FieldError(f"{path}: cannot read .npy field file ({exc})") from exc
    if array.ndim != 2 or array.size == 0:
        raise FieldError(
            f"{path}: field array has shape {array.shape}; a non-empty 2-D array is required"
        )
    if array.dtype == np.uint8:
        return array / 255.0
    if not np.issubdtype(array.dtype, np.floating):
        raise FieldError(
            f"{path}: field array has dtype {array.dtype}; allowed are floating point "
            "(values in [0, 1]) or uint8 (grey levels 0..255)"
        )
    if not np.all(np.isfinite(array)):
        raise FieldError(
            f"{path}: field array contains NaN or infinite values; values in [0, 1] are required"
        )
    low, high = array.min(), array.max()
    if low < 0 or high > 1:
        raise FieldError(
            f"{path}: field values span [{low}, {high}]; floating point values must lie in [0, 1]"
        )
    return array.astype(np.float64)


def _load_png(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            if image.mode not in _PNG_MODES:
                raise FieldError(
                    f"{path}: PNG mode {image.mode!r} is not an 8-bit image; allowed modes are "
                    f"{', '.join(_PNG_MODES)}"
                )
            grey = np.asarray(image.convert("L"))
    except (OSError, UnidentifiedImageError) as exc:
        raise FieldError(f"{path}: cannot read PNG field file ({exc})") from exc
    return grey / 255.0


def load_field(path) -> np.ndarray:
    """Load a field image as float64 in [0, 1] from a ``.npy`` array or a ``.png`` image.

    A ``.npy`` array must be 2-D and either floating point in [0, 1] (taken as it is) or uint8
    grey levels; a PNG is converted to 8-bit grey ("L"). Both grey forms are divided by 255.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _load_npy(path)
    if suffix == ".png":
        return _load_png(path)
    raise FieldError(
        f"{path}: unsupported field file suffix {path.suffix!r}; allowed are {', '.join(_SUFFIXES)}"
    )


def pixel_size_m(image_shape: tuple[int, int], world_size_m: float) -> tuple[float, float]:
    """(y, x) size in metres of one pixel of an image stretched over the D x D world."""
    rows, cols = image_shape
    return world_size_m / rows, world_size_m / cols


def _cell_pixel_ranges(n_cells: int, cell_m: float, pixel_m: float, n_px: int):
    """Start (inclusive) and end (exclusive) pixel index of every cell along one axis.

    A cell takes every pixel that overlaps it (floor of its low edge, ceil of its high edge in
    pixel units), so divisible sizes tile the image exactly and every cell gets a pixel.
    """
    edges = np.arange(n_cells + 1) * cell_m / pixel_m
    nearest = np.round(edges)
    edges = np.where(np.isclose(edges, nearest, rtol=0.0, atol=1e-9), nearest, edges)
    starts = np.clip(np.floor(edges[:-1]).astype(np.int64), 0, n_px - 1)
    ends = np.clip(np.ceil(edges[1:]).astype(np.int64), starts + 1, n_px)
    return starts, ends


def _min_over_ranges(array: np.ndarray, starts: np.ndarray, ends: np.ndarray, axis: int):
    """Minimum of ``array`` over each [start, end) slice along ``axis``, in one reduceat."""
    # reduceat over the interleaved (start, end) pairs gives the wanted minima at even
    # positions; one padding slice keeps an end equal to the length a valid index.
    padded = np.concatenate([array, np.take(array, [-1], axis=axis)], axis=axis)
    bounds = np.column_stack([starts, ends]).ravel()
    minima = np.minimum.reduceat(padded, bounds, axis=axis)
    return np.take(minima, np.arange(0, bounds.size, 2), axis=axis)


def cell_values(image: np.ndarray, world_size_m: float, cell_m: float) -> np.ndarray:
    """True value of every cell: the minimum of the image over the pixels inside the cell.

    The image (``image[y_px, x_px]``) is stretched over the D x D world, each pixel a constant
    patch; cell ``(r, c)`` covers y in [r * cell_m, (r + 1) * cell_m) and x in
    [c * cell_m, (c + 1) * cell_m). Returns an (n, n) array, n = round(world_size_m / cell_m).
    Taking the minimum follows the reference, whose sources are the field's minima.
    """
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 2 or image.size == 0:
        raise FieldError(f"field image has shape {image.shape}; a non-empty 2-D array is required")
    if not (world_size_m > 0 and cell_m > 0):
        raise ValueError(f"world size ({world_size_m}) and cell size ({cell_m}) must be positive")
    n = round(world_size_m / cell_m)
    if n < 1:
        raise ValueError(f"cell size {cell_m} m exceeds the world size {world_size_m} m")
    pixel_y, pixel_x = pixel_size_m(image.shape, world_size_m)
    row_starts, row_ends = _cell_pixel_ranges(n, cell_m, pixel_y, image.shape[0])
    col_starts, col_ends = _cell_pixel_ranges(n, cell_m, pixel_x, image.shape[1])
    rows = _min_over_ranges(image, row_starts, row_ends, axis=0)
    return _min_over_ranges(rows, col_starts, col_ends, axis=1)


def to_u8(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] (a field, or beliefs of it) in 256 grey levels; NaN as 0."""
    return np.round(np.clip(np.nan_to_num(values, nan=0.0), 0.0, 1.0) * 255).astype(np.uint8)
