"""Tests of sim.field: Perlin reference fields, field files and per-cell true values."""

import numpy as np
import pytest
import vnoise
from PIL import Image

from sim.field import (
    FieldError,
    cell_values,
    load_field,
    perlin_field,
    perlin_noise2,
    pixel_size_m,
)

SIZE, SCALE, REPEAT, LACUNARITY, PERSISTENCE = 500, 200.0, 500, 2.1, 0.5


def reference_grey(values):
    """The reference code's normalisation to 0..255 grey levels."""
    return ((values - values.min()) / (values.max() - values.min()) * 255).astype(np.uint8)


def vnoise_image(field_index, octaves):
    coords = np.arange(SIZE) / SCALE
    return vnoise.Noise().noise2(
        coords, coords, octaves, PERSISTENCE, LACUNARITY, REPEAT, REPEAT, field_index,
        grid_mode=True,
    )


def own_image(field_index, octaves):
    coords = np.arange(SIZE) / SCALE
    return perlin_noise2(
        coords[:, None], coords[None, :], octaves, PERSISTENCE, LACUNARITY, REPEAT, REPEAT,
        field_index,
    )


# --- Perlin noise ------------------------------------------------------------------------------


def test_permutation_table_matches_vnoise():
    from sim.field import _PERM
    from vnoise._tables import PERM

    assert _PERM.tolist() == list(PERM)


@pytest.mark.parametrize("field_index", [0, 3])
@pytest.mark.parametrize("octaves", [1, 3, 5])
def test_pnoise2_matches_vnoise_on_reference_image(field_index, octaves):
    ours = own_image(field_index, octaves)
    theirs = vnoise_image(field_index, octaves)
    assert ours.shape == theirs.shape == (SIZE, SIZE)
    raw_diff = np.abs(ours - theirs).max()
    assert raw_diff < 1e-5, f"max abs raw difference {raw_diff:.3g}"
    grey_diff = np.abs(reference_grey(ours).astype(int) - reference_grey(theirs)).max()
    assert grey_diff <= 1, f"max grey-level difference {grey_diff} (raw {raw_diff:.3g})"
    field = perlin_field(field_index, octaves)
    field_vs_vnoise = np.abs(np.round(field * 255) - reference_grey(theirs)).max()
    assert field_vs_vnoise <= 1, f"perlin_field differs from vnoise by {field_vs_vnoise} levels"


def test_pnoise2_repeat_wrapping_and_negative_coordinates_match_vnoise():
    # Integer repeats and lacunarity 2 keep vnoise's int(repeat * freq) equal to the C float.
    rng = np.random.default_rng(7)
    x = rng.uniform(-20.0, 20.0, 2000)
    y = rng.uniform(-20.0, 20.0, 2000)
    for octaves in (1, 3):
        ours = perlin_noise2(x, y, octaves, 0.6, 2.0, 4, 6, 0)
        theirs = vnoise.Noise().noise2(x, y, octaves, 0.6, 2.0, 4, 6, 0, grid_mode=False)
        diff = np.abs(ours - theirs).max()
        assert diff < 1e-5, f"octaves={octaves}: max abs difference {diff:.3g}"


def test_pnoise2_is_periodic_in_repeat():
    x = np.linspace(0.0, 3.9, 40)[:, None]
    y = np.linspace(0.0, 5.9, 30)[None, :]
    base = perlin_noise2(x, y, 3, 0.5, 2.0, 4, 6)
    shifted = perlin_noise2(x + 4, y + 12, 3, 0.5, 2.0, 4, 6)
    np.testing.assert_allclose(shifted, base, atol=1e-5)


def test_pnoise2_scalar_and_broadcasting():
    value = perlin_noise2(0.3, 0.7, octaves=2)
    assert value.shape == () and value.dtype == np.float64
    grid = perlin_noise2(np.array([[0.3], [1.2]]), np.array([0.7, 2.5, 3.1]), octaves=2)
    assert grid.shape == (2, 3)
    assert grid[0, 0] == value
    assert perlin_noise2(2.0, 3.0) == 0.0  # lattice points are zeros of Perlin noise


def test_pnoise2_rejects_bad_octaves():
    for octaves in (0, -1, 1.5):
        with pytest.raises(ValueError, match="octaves"):
            perlin_noise2(0.1, 0.2, octaves=octaves)


def test_perlin_field_range_dtype_and_grey_levels():
    field = perlin_field(0, 3)
    assert field.shape == (SIZE, SIZE) and field.dtype == np.float64
    assert field.min() == 0.0 and field.max() == 1.0
    levels = field * 255
    np.testing.assert_array_equal(levels, np.round(levels))
    np.testing.assert_array_equal(reference_grey(own_image(0, 3)) / 255.0, field)


def test_perlin_field_is_deterministic_and_depends_on_index_and_octaves():
    field = perlin_field(1, 5, size_px=120)
    np.testing.assert_array_equal(field, perlin_field(1, 5, size_px=120))
    assert np.mean(field != perlin_field(2, 5, size_px=120)) > 0.5
    assert np.mean(field != perlin_field(1, 1, size_px=120)) > 0.5


def test_perlin_field_orientation_rows_are_noise_x():
    field_index, octaves, size = 4, 3, 40
    field = perlin_field(field_index, octaves, size_px=size)
    i, j = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    raw = perlin_noise2(i / SCALE, j / SCALE, octaves, PERSISTENCE, LACUNARITY, REPEAT, REPEAT,
                        field_index)
    np.testing.assert_array_equal(field, reference_grey(raw) / 255.0)
    assert not np.array_equal(field, field.T)


# --- field files -------------------------------------------------------------------------------


def test_load_field_npy_float_and_uint8(tmp_path):
    values = np.random.default_rng(0).uniform(0.0, 1.0, (8, 5))
    np.save(tmp_path / "f.npy", values)
    loaded = load_field(tmp_path / "f.npy")
    assert loaded.dtype == np.float64
    np.testing.assert_array_equal(loaded, values)

    np.save(tmp_path / "f32.npy", values.astype(np.float32))
    np.testing.assert_array_equal(load_field(str(tmp_path / "f32.npy")), values.astype(np.float32))

    grey = np.arange(40, dtype=np.uint8).reshape(5, 8) * 6
    np.save(tmp_path / "g.npy", grey)
    np.testing.assert_array_equal(load_field(tmp_path / "g.npy"), grey / 255.0)


def test_load_field_png_grey_and_rgb(tmp_path):
    grey = (np.arange(60).reshape(6, 10) * 4).astype(np.uint8)
    Image.fromarray(grey, mode="L").save(tmp_path / "g.png")
    loaded = load_field(tmp_path / "g.png")
    assert loaded.dtype == np.float64
    np.testing.assert_array_equal(loaded, grey / 255.0)

    rgb = np.stack([grey, 255 - grey, grey // 2], axis=-1)
    Image.fromarray(rgb, mode="RGB").save(tmp_path / "c.PNG")
    expected = np.asarray(Image.fromarray(rgb, mode="RGB").convert("L")) / 255.0
    np.testing.assert_array_equal(load_field(tmp_path / "c.PNG"), expected)


def test_load_field_round_trips_a_perlin_png(tmp_path):
    field = perlin_field(2, 3, size_px=64)
    Image.fromarray(np.round(field * 255).astype(np.uint8)).save(tmp_path / "p.png")
    np.testing.assert_array_equal(load_field(tmp_path / "p.png"), field)


def test_load_field_rejects_bad_suffix(tmp_path):
    with pytest.raises(FieldError, match=r"field\.jpg.*'\.jpg'.*\.npy, \.png"):
        load_field(tmp_path / "field.jpg")


@pytest.mark.parametrize(
    "array, message",
    [
        (np.array([[0.1, np.nan], [0.2, 0.3]]), "NaN"),
        (np.array([[0.1, 1.5], [0.2, -0.1]]), r"span \[-0\.1, 1\.5\].*\[0, 1\]"),
        (np.zeros((2, 3, 3)), r"shape \(2, 3, 3\).*2-D"),
        (np.zeros((3, 3), dtype=np.int64), "dtype int64.*uint8"),
        (np.zeros((0, 3)), "non-empty"),
    ],
    ids=["nan", "out-of-range", "3-d", "int64", "empty"],
)
def test_load_field_rejects_bad_npy(tmp_path, array, message):
    path = tmp_path / "bad.npy"
    np.save(path, array)
    with pytest.raises(FieldError, match=message) as info:
        load_field(path)
    assert str(path) in str(info.value)


def test_load_field_rejects_unreadable_and_16_bit_png(tmp_path):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    with pytest.raises(FieldError, match="broken.png: cannot read PNG"):
        load_field(broken)

    deep = tmp_path / "deep.png"
    Image.fromarray(np.full((4, 4), 40000, dtype=np.uint16)).save(deep)
    with pytest.raises(FieldError, match="deep.png: PNG mode .* allowed modes"):
        load_field(deep)


# --- cell values -------------------------------------------------------------------------------


def test_cell_values_minimum_on_hand_made_image():
    image = np.array(
        [
            [0.9, 0.8, 0.7, 0.6],
            [0.5, 0.4, 0.3, 0.95],
            [0.2, 0.85, 0.75, 0.65],
            [0.55, 0.45, 0.1, 0.35],
        ]
    )
    # World 20 m over 4 px: 5 m pixels, 10 m cells of 2 x 2 px.
    expected = np.array([[0.4, 0.3], [0.2, 0.1]])
    np.testing.assert_array_equal(cell_values(image, 20.0, 10.0), expected)
    np.testing.assert_array_equal(cell_values(image, 20.0, 5.0), image)
    assert cell_values(image, 20.0, 20.0).tolist() == [[0.1]]


def test_cell_values_orientation_rows_are_y():
    image = np.ones((500, 500))
    image[3, 40] = 0.0  # y = 3 m, x = 40 m with D = 500 m
    cells = cell_values(image, 500.0, 10.0)
    assert np.argwhere(cells == 0.0).tolist() == [[0, 4]]


@pytest.mark.parametrize("world_size, block", [(100.0, 50), (200.0, 25), (500.0, 10)])
def test_cell_values_tile_a_500_px_image_exactly(world_size, block):
    image = perlin_field(0, 5)
    cells = cell_values(image, world_size, 10.0)
    n = round(world_size / 10.0)
    assert cells.shape == (n, n)
    assert pixel_size_m(image.shape, world_size) == (world_size / 500, world_size / 500)
    expected = image.reshape(n, block, n, block).min(axis=(1, 3))
    np.testing.assert_array_equal(cells, expected)


def brute_force_cell_values(image, world_size, cell):
    """Minimum over every pixel whose area overlaps the cell, by explicit geometry."""
    rows, cols = image.shape
    n = round(world_size / cell)
    out = np.empty((n, n))
    for r in range(n):
        for c in range(n):
            values = [
                image[py, px]
                for py in range(rows)
                for px in range(cols)
                if py * world_size / rows < (r + 1) * cell
                and (py + 1) * world_size / rows > r * cell
                and px * world_size / cols < (c + 1) * cell
                and (px + 1) * world_size / cols > c * cell
            ]
            out[r, c] = min(values)
    return out


@pytest.mark.parametrize(
    "shape, world_size, cell",
    [((37, 53), 100.0, 10.0), ((23, 23), 100.0, 10.0), ((6, 4), 100.0, 10.0), ((50, 70), 70.0, 7.0)],
)
def test_cell_values_non_integer_and_non_square_ratios(shape, world_size, cell):
    image = np.random.default_rng(3).uniform(0.0, 1.0, shape)
    cells = cell_values(image, world_size, cell)
    np.testing.assert_array_equal(cells, brute_force_cell_values(image, world_size, cell))


def test_cell_values_rejects_bad_input():
    with pytest.raises(FieldError, match="2-D"):
        cell_values(np.zeros((2, 2, 2)), 100.0, 10.0)
    with pytest.raises(ValueError, match="positive"):
        cell_values(np.zeros((4, 4)), 100.0, 0.0)
    with pytest.raises(ValueError, match="exceeds"):
        cell_values(np.zeros((4, 4)), 10.0, 30.0)
