"""SliceProfile.plies: the batched fibre placement equals the one-try-at-a-time loop, and the ply
count is bounded by what the texture resolves."""
import numpy as np
import pytest

from clvox.errors import InputError
from clvox.types.profile import MIN_PLY_TEXELS, SliceProfile, _place_fibers, max_plies, ply_layout


def one_at_a_time(rng, centre, ply_r, fr, count):
    """The placement rule as a plain loop (the reference)."""
    placed = []
    for _ in range(count * 200):
        if len(placed) == count:
            break
        r = (ply_r - fr) * np.sqrt(rng.random())
        a = 2.0 * np.pi * rng.random()
        p = centre + r * np.array([np.cos(a), np.sin(a)])
        if all(np.hypot(*(p - q)) >= 2.0 * fr for q in placed):
            placed.append(p)
    return np.array(placed).reshape(-1, 2)


@pytest.mark.parametrize("n_plies, count, seed", [(1, 60, 0), (3, 60, 1), (7, 20, 2), (40, 30, 4)])
def test_batched_placement_is_the_sequential_one(n_plies, count, seed):
    ply_r, centres = ply_layout(n_plies)
    fr = ply_r * np.sqrt(0.45 / count)
    a, b = np.random.default_rng(seed), np.random.default_rng(seed)
    for centre in centres[:3]:
        got, want = _place_fibers(a, centre, ply_r, fr, count), one_at_a_time(b, centre, ply_r, fr, count)
        assert np.array_equal(got, want)
        assert a.random() == b.random()  # the generator is left where the loop leaves it


def test_ply_count_is_bounded_by_the_resolution():
    for res in (32, 128, 256):
        most = max_plies(res)
        assert ply_layout(most)[0] * res >= MIN_PLY_TEXELS > ply_layout(most + 1)[0] * res
    assert max_plies(128) == 97
    with pytest.raises(InputError, match="n_plies 300: each ply would be 1.33 texels wide at res 128; at most 97"):
        SliceProfile.plies(300)
    for bad in (0, -1, 2.5, True, "3"):
        with pytest.raises(InputError, match="n_plies must be a positive integer"):
            SliceProfile.plies(bad)
    prof = SliceProfile.plies(max_plies(32), res=32)
    assert prof.shape == (32, 32) and 0 < float(prof.density.mean()) < 1
