"""clvox.rendering without Mitsuba: the variant choice and its errors."""
import pytest

import clvox
from clvox import InputError
from clvox.export import mitsuba3


def test_scenes_with_many_media_render_with_scalar_without_probing(tmp_path):
    media = "".join(f'<medium type="homogeneous" id="m{i}"/>' for i in range(mitsuba3.LLVM_MAX_MEDIA + 1))
    (tmp_path / "s.xml").write_text(f'<scene version="3.0.0">{media}</scene>')
    said = []
    assert clvox.rendering.choose_variant(tmp_path / "s.xml", log=said.append) == ("scalar_rgb", None)
    assert "compile for minutes" in said[0]
    (tmp_path / "bad.xml").write_text("<scene")
    with pytest.raises(InputError, match="not a readable XML"):
        clvox.rendering.count_media(tmp_path / "bad.xml")
    with pytest.raises(InputError, match="variant"):
        clvox.rendering.choose_variant(tmp_path / "s.xml", variant="scalar rgb; rm")
