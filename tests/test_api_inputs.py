"""Every public entry point refuses wrong types and values with an InputError that names the
argument (clvox.checks' one style), before any work: strings, None, arrays of the wrong shape,
out-of-range numbers. Also the empty scene and the voxel larger than the cloth."""
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import clvox
from clvox import Camera, InputError, Light, SliceProfile
from clvox.types.scene import Scene

EYE, TARGET = (4.0, -6.0, 5.0), (1.0, 1.0, 0.0)
TWILL = Path(__file__).resolve().parents[1] / "examples" / "scenes" / "twill.wif"


@pytest.fixture(scope="module")
def o(tmp_path_factory):
    """A small scene, its slices, a grid, a camera, an existing scene file and a fresh folder."""
    scene = clvox.generate.plain_weave(3, 3, radius=0.25)
    slices = clvox.make_slices(scene, spacing=0.045, backend="numpy")  # 0.45 of the voxel size 0.1 below
    tmp = tmp_path_factory.mktemp("inputs")
    (tmp / "scene.xml").write_text("<scene version='3.0.0'/>")
    return SimpleNamespace(scene=scene, slices=slices, grid=clvox.voxelize(slices, 0.1, backend="numpy"),
                           cam=Camera.look_at(EYE, TARGET, width=32, height=24), xml=tmp / "scene.xml",
                           out=tmp / "out")


def cam(**kw):
    return Camera(**{"eye": EYE, "target": TARGET, **kw})


# (argument named in the message, call)
CASES = [
    # Camera, Light
    ("eye", lambda o: cam(eye="abc")),
    ("eye", lambda o: cam(eye=(1.0, 2.0))),
    ("target", lambda o: cam(target=None)),
    ("up", lambda o: cam(up=np.zeros((3, 3)))),
    ("fov_deg", lambda o: cam(fov_deg="wide")),
    ("fov_deg", lambda o: cam(fov_deg=np.nan)),
    ("fov_deg", lambda o: cam(fov_deg=180)),
    ("width", lambda o: cam(width="640")),
    ("width", lambda o: cam(width=0)),
    ("height", lambda o: cam(height=None)),
    ("height", lambda o: cam(height=2.5)),
    ("projection", lambda o: cam(projection=3)),
    ("ortho_height", lambda o: cam(projection="orthographic", ortho_height="x")),
    ("near", lambda o: cam(near="x")),
    ("far", lambda o: cam(far=None)),
    ("lo", lambda o: Camera.framing("lo", (1, 1, 1))),
    ("hi", lambda o: Camera.framing((0, 0, 0), [1, 1])),
    ("direction", lambda o: Camera.framing((0, 0, 0), (1, 1, 1), direction=(0, 0, 0))),
    ("width", lambda o: Camera.framing((0, 0, 0), (1, 1, 1), width=-1)),
    ("direction", lambda o: Light(direction="down")),
    ("direction", lambda o: Light(direction=(0, 0, 0))),
    ("color", lambda o: Light(color=(1, 1))),
    ("intensity", lambda o: Light(intensity="bright")),
    ("ambient", lambda o: Light(ambient=None)),
    ("ambient", lambda o: Light(ambient=2.0)),
    # SliceProfile
    ("density", lambda o: SliceProfile("abc", np.zeros((4, 4, 3)))),
    ("density", lambda o: SliceProfile([[0, 1], [0]], np.zeros((2, 2, 3)))),
    ("albedo", lambda o: SliceProfile(np.zeros((4, 4)), np.zeros((4, 4)))),
    ("res", lambda o: SliceProfile.disc("big")),
    ("albedo", lambda o: SliceProfile.disc(16, albedo="red")),
    ("n_plies", lambda o: SliceProfile.plies("3")),
    ("fibers_per_ply", lambda o: SliceProfile.plies(3, fibers_per_ply=0)),
    ("res", lambda o: SliceProfile.plies(3, res=None)),
    ("occlusion", lambda o: SliceProfile.plies(3, occlusion="x")),
    ("fiber_radius", lambda o: SliceProfile.plies(3, fiber_radius="x")),
    ("seed", lambda o: SliceProfile.plies(3, seed="x")),
    ("albedo", lambda o: SliceProfile.plies(3, albedo=(0.5, 0.5))),
    ("path", lambda o: SliceProfile.from_image(None)),
    # make_slices
    ("scene", lambda o: clvox.make_slices("scene.wif")),
    ("samples_per_segment", lambda o: clvox.make_slices(o.scene, "8")),
    ("samples_per_segment", lambda o: clvox.make_slices(o.scene, 2.5)),
    ("spacing", lambda o: clvox.make_slices(o.scene, spacing=-1.0)),
    ("spacing", lambda o: clvox.make_slices(o.scene, spacing=np.ones(3))),
    ("backend", lambda o: clvox.make_slices(o.scene, backend="cuda")),
    # voxelize
    ("scene_or_slices", lambda o: clvox.voxelize(None, 0.1)),
    ("scene_or_slices", lambda o: clvox.voxelize("weave.wif", 0.1)),
    ("voxel_size", lambda o: clvox.voxelize(o.slices, "0.1")),
    ("voxel_size", lambda o: clvox.voxelize(o.slices, -0.1)),
    ("block_size", lambda o: clvox.voxelize(o.slices, 0.1, block_size="32")),
    ("block_size", lambda o: clvox.voxelize(o.slices, 0.1, block_size=12)),
    ("msaa", lambda o: clvox.voxelize(o.slices, 0.1, msaa=3)),
    ("interpolation", lambda o: clvox.voxelize(o.slices, 0.1, interpolation="nearest")),
    ("axes", lambda o: clvox.voxelize(o.slices, 0.1, axes="xw")),
    ("raster_scale", lambda o: clvox.voxelize(o.slices, 0.1, raster_scale=0)),
    ("density", lambda o: clvox.voxelize(o.slices, 0.1, density="min")),
    ("bounds", lambda o: clvox.voxelize(o.slices, 0.1, bounds=((0, 0), (1, 1)))),
    ("memory_budget", lambda o: clvox.voxelize(o.slices, 0.1, memory_budget="1G")),
    ("spacing", lambda o: clvox.voxelize(o.slices, 0.1, spacing="x")),
    ("backend", lambda o: clvox.voxelize(o.slices, 0.1, backend="cuda")),
    ("chunked", lambda o: clvox.voxelize(o.slices, 0.1, chunked="no")),
    ("progress", lambda o: clvox.voxelize(o.slices, 0.1, progress=5)),
    ("voxel_size", lambda o: clvox.voxelize_chunks(o.slices, None)),
    ("client", lambda o: clvox.voxelize(o.slices, 0.1, client="tcp://127.0.0.1:8786")),
    ("client", lambda o: clvox.voxelize(o.slices, 0.1, backend="numpy", client=object())),
    ("client", lambda o: clvox.voxelize_chunks(o.slices, 0.1, client=42)),
    # plan
    ("scene", lambda o: clvox.plan("weave.wif", None)),
    ("scene", lambda o: clvox.plan([], None)),
    ("camera", lambda o: clvox.plan(o.scene, "camera")),
    ("memory_budget", lambda o: clvox.plan(o.scene, None, memory_budget=-1)),
    ("quality", lambda o: clvox.plan(o.scene, None, quality="best")),
    ("voxel_size", lambda o: clvox.plan(o.scene, None, voxel_size="x")),
    # preview
    ("scene_or_slices", lambda o: clvox.preview("slices", o.cam)),
    ("camera", lambda o: clvox.preview(o.slices, None)),
    ("light", lambda o: clvox.preview(o.slices, o.cam, "light")),
    ("shading", lambda o: clvox.preview(o.slices, o.cam, shading=1)),
    ("shadows", lambda o: clvox.preview(o.slices, o.cam, shadows="yes")),
    ("background", lambda o: clvox.preview(o.slices, o.cam, background="red")),
    ("background", lambda o: clvox.preview(o.slices, o.cam, background=(1, 1))),
    ("sort", lambda o: clvox.preview(o.slices, o.cam, sort="bubble")),
    ("backend", lambda o: clvox.preview(o.slices, o.cam, backend="gl")),
    ("specular", lambda o: clvox.preview(o.slices, o.cam, specular="x")),
    ("shadow_size", lambda o: clvox.preview(o.slices, o.cam, shadow_size=0)),
    ("shadow_delta", lambda o: clvox.preview(o.slices, o.cam, shadow_delta="x")),
    ("grid", lambda o: clvox.preview(o.slices, o.cam, grid="grid.npz", overlay="blocks")),
    ("overlay", lambda o: clvox.preview(o.slices, o.cam, overlay=None)),
    ("overlay", lambda o: clvox.preview(o.slices, o.cam, grid=o.grid, overlay="outline")),
    ("aovs", lambda o: clvox.preview(o.slices, o.cam, aovs=1)),
    ("max_entries", lambda o: clvox.preview(o.slices, o.cam, max_entries=0)),
    ("t_min", lambda o: clvox.preview(o.slices, o.cam, t_min=1.0)),
    ("samples_per_segment", lambda o: clvox.preview(o.scene, o.cam, samples_per_segment="x")),
    # raycast
    ("grid", lambda o: clvox.raycast("grid", o.cam)),
    ("camera", lambda o: clvox.raycast(o.grid, "camera")),
    ("field", lambda o: clvox.raycast(o.grid, o.cam, field=3)),
    ("field", lambda o: clvox.raycast(o.grid, o.cam, field="temperature")),
    ("mode", lambda o: clvox.raycast(o.grid, o.cam, mode="x")),
    ("colormap", lambda o: clvox.raycast(o.grid, o.cam, colormap="no-such-map")),
    ("colormap", lambda o: clvox.raycast(o.grid, o.cam, colormap={})),
    ("step", lambda o: clvox.raycast(o.grid, o.cam, step=0)),
    ("density_scale", lambda o: clvox.raycast(o.grid, o.cam, density_scale="x")),
    ("value_range", lambda o: clvox.raycast(o.grid, o.cam, value_range=(1.0, 0.0))),
    ("value_range", lambda o: clvox.raycast(o.grid, o.cam, value_range="01")),
    ("background", lambda o: clvox.raycast(o.grid, o.cam, background=None)),
    ("t_min", lambda o: clvox.raycast(o.grid, o.cam, t_min="x")),
    # export.mitsuba
    ("grid", lambda o: clvox.export.mitsuba("grid.npz", o.out)),
    ("out_dir", lambda o: clvox.export.mitsuba(o.grid, None)),
    ("layout", lambda o: clvox.export.mitsuba(o.grid, o.out, layout="sparse")),
    ("brick_size", lambda o: clvox.export.mitsuba(o.grid, o.out, brick_size=0)),
    ("merge", lambda o: clvox.export.mitsuba(o.grid, o.out, merge="yes")),
    ("camera", lambda o: clvox.export.mitsuba(o.grid, o.out, camera="front")),
    ("light", lambda o: clvox.export.mitsuba(o.grid, o.out, light=(0, 0, -1))),
    ("density_scale", lambda o: clvox.export.mitsuba(o.grid, o.out, density_scale=-1)),
    ("sggx_sigma", lambda o: clvox.export.mitsuba(o.grid, o.out, sggx_sigma="x")),
    ("albedo", lambda o: clvox.export.mitsuba(o.grid, o.out, albedo=2.0)),
    ("spp", lambda o: clvox.export.mitsuba(o.grid, o.out, spp="64")),
    ("max_depth", lambda o: clvox.export.mitsuba(o.grid, o.out, max_depth=None)),
    ("compact", lambda o: clvox.export.mitsuba(o.grid, o.out, compact=None)),
    ("force", lambda o: clvox.export.mitsuba(o.grid, o.out, force="yes")),
    ("progress", lambda o: clvox.export.mitsuba(o.grid, o.out, progress=True)),
    ("bricks", lambda o: clvox.export.mitsuba(o.grid, o.out, bricks=np.ones((1, 1)))),
    # render
    ("scene_xml", lambda o: clvox.render(None)),
    ("scene_xml", lambda o: clvox.render(42)),
    ("spp", lambda o: clvox.render(o.xml, spp=0)),
    ("variant", lambda o: clvox.render(o.xml, variant=3)),
    ("seed", lambda o: clvox.render(o.xml, seed="x")),
    ("passes", lambda o: clvox.render(o.xml, passes=0)),
    ("progress", lambda o: clvox.render(o.xml, progress="yes")),
    ("log", lambda o: clvox.render(o.xml, log="render.log")),
    ("info", lambda o: clvox.render(o.xml, info=[])),
    ("timeout", lambda o: clvox.render(o.xml, timeout=-1)),
    # load_scene
    ("path", lambda o: clvox.load_scene(None)),
    ("repeats", lambda o: clvox.load_scene(TWILL, repeats="x")),
]


@pytest.mark.parametrize("name, call", CASES, ids=[f"{i}-{name}" for i, (name, _) in enumerate(CASES)])
def test_bad_input_is_an_input_error_naming_the_argument(o, name, call):
    with pytest.raises(InputError) as err:
        call(o)
    assert name in str(err.value), str(err.value)
    assert not o.out.exists()  # nothing written


def test_an_empty_scene_is_refused_as_plan_refuses_it():
    empty = Scene([])
    with pytest.raises(InputError, match="plan: the scene has no yarns"):
        clvox.plan(empty, None)
    for backend in ("opencl", "numpy"):
        with pytest.raises(InputError, match="voxelize: the scene has no yarns"):
            clvox.voxelize(empty, 0.1, backend=backend)
        none = clvox.make_slices(empty, backend=backend)  # both builds: no slices
        assert len(none) == 0
        grid = clvox.voxelize(none, 0.1, backend=backend)  # ready-made empty slices: an empty grid, said so
        assert grid.n_blocks == 0 and grid.meta["notes"] == ["the grid is empty: no fragment landed in it"]


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_a_voxel_larger_than_the_cloth_is_noted(o, backend):
    fine = clvox.voxelize(o.slices, 0.1, backend=backend)
    assert "notes" not in fine.meta and fine.n_blocks > 0
    coarse = clvox.voxelize(o.slices, 100.0, backend=backend)
    assert coarse.n_blocks == 0
    notes = coarse.meta["notes"]
    assert "voxel size 100 is larger than the yarns' diameter 0.5" in notes[0]
    assert "the whole cloth, " in notes[0] and "fits in one voxel" in notes[0]
    assert notes[1] == "the grid is empty: no fragment landed in it"
    thick = clvox.voxelize(o.slices, 0.75, backend=backend)  # coarser than a yarn, finer than the cloth
    assert thick.n_blocks > 0 and len(thick.meta["notes"]) == 1 and "fits in one voxel" not in thick.meta["notes"][0]


def test_the_prep_command_prints_the_notes(tmp_path, capsys):
    from clvox.commands import main

    path = tmp_path / "weave.npz"
    clvox.save_scene(clvox.generate.plain_weave(3, 3, radius=0.25), path)
    code = main(["prep", str(path), "--voxel-size", "100", "--size", "32x24", "-o", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert "clvox prep: warning: voxel size 100 is larger than the yarns' diameter 0.5" in err
    assert code == 2 and not (tmp_path / "out").exists()  # then the export refuses the empty grid
