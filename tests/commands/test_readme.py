"""The README's commands as a new user pastes them: the two at the top, the Python quick start and
examples/prep_and_render.sh (at a small size), so that they cannot rot."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
BIN = Path(sys.executable).parent


def blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```$", text, re.S | re.M)


def top_blocks() -> list[tuple[str, str]]:
    """(language, body) of the fenced blocks before the first section."""
    head = README[:README.index("\n## ")]
    return re.findall(r"^```(\w*)\n(.*?)^```$", head, re.S | re.M)


def quick_start() -> str:
    section = README[README.index("## Quick start"):]
    return blocks(section, "python")[0]


def test_two_commands_at_the_top_and_ci_runs_them():
    top = top_blocks()
    assert [lang for lang, _ in top] == ["sh", "sh"]
    first, second = (body.strip() for _, body in top)
    assert "\n" not in first and second == ".venv/bin/python -m pytest"
    for step in ("apt-get install -y", "python3 -m venv .venv", ".venv/bin/pip install -e \".[all]\"",
                 ".venv/bin/clvox prep examples/scenes/twill.wif -o runs/first", ".venv/bin/clvox render runs/first/",
                 "echo \"images: runs/first/preview.png"):
        assert step in first
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'first=$(block 1)' in ci and 'second=$(block 2)' in ci
    assert 'sh -c "$first"' in ci and 'sh -c "$second"' in ci


def ci_block(n: int) -> str:
    """What .ci/run's awk extracts as the README's block ``n``."""
    ci = (ROOT / ".ci" / "run").read_text()
    func = re.search(r"^block\(\) \{.*\}$", ci, re.M).group(0)
    return subprocess.run(["bash", "-c", f"{func}; block {n}"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()


def test_ci_extracts_exactly_the_readme_commands():
    (_, first), (_, second) = top_blocks()
    assert ci_block(1) == first.strip() and ci_block(2) == second.strip()


@pytest.mark.parametrize("shell", ["sh", "bash"])
@pytest.mark.parametrize("uid, sudo", [(0, False), (1000, True)])
def test_first_command_uses_sudo_only_when_not_root(tmp_path, shell, uid, sudo):
    """The install part of the first command with stand-ins for id, sudo and apt-get: sudo only for
    a user who is not root, in bash and in sh (dash)."""
    first = top_blocks()[0][1].strip()
    install = first[:first.index(" && python3 -m venv")]
    stubs = tmp_path / "bin"
    stubs.mkdir()
    log = tmp_path / "log"
    for name, body in (("id", f'echo {uid}'), ("sudo", f'echo "sudo $*" >> {log}; exec "$@"'),
                       ("apt-get", f'echo "apt-get $*" >> {log}')):
        (stubs / name).write_text(f"#!/bin/sh\n{body}\n")
        (stubs / name).chmod(0o755)
    env = {**os.environ, "PATH": f"{stubs}:/usr/bin:/bin"}
    subprocess.run([shell, "-c", install], env=env, check=True, cwd=tmp_path)
    calls = log.read_text().splitlines()
    apt = [c for c in calls if c.startswith("apt-get")]
    assert [c.split()[1] for c in apt] == ["update", "install"]
    assert sum(c.startswith("sudo") for c in calls) == (2 if sudo else 0)


def test_examples_write_their_own_folders():
    """Each README command block, the Python session and the example script write their own
    folder under runs/ (a block may put several files in its folder)."""
    written = [{Path(p).parts[:2] for p in re.findall(r"-o (\S+)", body)} for body in blocks(README, "sh")]
    written.append({Path(p).parts[:2] for body in blocks(README, "python") for p in re.findall(r'"(runs/[^"]+)"', body)})
    script = (ROOT / "examples" / "prep_and_render.sh").read_text()
    written.append({("runs", re.search(r'OUT="\$\{1:-runs/(\w+)\}"', script).group(1))})
    folders = [d for w in written for d in w]
    assert len(folders) == len(set(folders)), folders
    assert all(d[0] == "runs" for d in folders), folders


def workdir(tmp_path: Path) -> Path:
    """A fresh folder with the repository's examples/ and tests/data, where README snippets run."""
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "data").symlink_to(ROOT / "tests" / "data")
    return tmp_path


@pytest.mark.mitsuba
def test_python_quick_start_runs_twice(tmp_path):
    code = quick_start()
    small = code.replace("width=320, height=240", "width=48, height=36").replace("spp=16", "spp=2")
    assert small.count("width=48") == 1 and small.count("spp=2") == 1, "the quick start's size or spp moved"
    cwd = workdir(tmp_path)
    for _ in range(2):  # re-runnable: it replaces its own folder
        r = subprocess.run([sys.executable, "-c", small], cwd=cwd, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
    out = cwd / "runs" / "quickstart"
    assert {"scene.xml", "preview.png", "render.png", "export.json"} <= {p.name for p in out.iterdir()}


@pytest.mark.mitsuba
def test_example_script_at_a_small_size(tmp_path):
    out = tmp_path / "example"
    env = {**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}"}
    r = subprocess.run(["sh", str(ROOT / "examples" / "prep_and_render.sh"), str(out), "48x36", "1"], env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert {"scene.xml", "preview.png", "render.exr", "render.png", "prep.json"} <= {p.name for p in out.iterdir()}
    assert f"images: {out}/preview.png" in r.stdout
    # stderr is no terminal here: a line per stage, with its seconds
    assert re.search(r"^voxelize  \d+\.\d\d s$", r.stderr, re.M) and re.search(r"^export  \d+\.\d\d s$", r.stderr, re.M)
    assert re.search(r"^render \(load, compile, passes\)  \d+\.\d\d s$", r.stderr, re.M)
