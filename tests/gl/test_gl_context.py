import numpy as np
import pytest

pytest.importorskip("moderngl")

from clvox.gl.context import create_context, renderer, sample_positions, supported_sample_counts  # noqa: E402

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def ctx():
    return create_context(430)


def test_context_is_gl43(ctx):
    assert ctx.version_code >= 430
    assert renderer(ctx)


def test_sample_positions_lie_in_the_pixel(ctx):
    for s in supported_sample_counts(ctx):
        pos = sample_positions(ctx, s)
        assert pos.shape == (s, 2)
        assert np.all((pos >= 0) & (pos < 1))
        assert len({tuple(p) for p in pos}) == s
