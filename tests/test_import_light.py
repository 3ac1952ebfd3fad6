"""`import diffhead` pulls in torch and numpy only: no simulator, vision, plotting or graph libs."""

import subprocess
import sys

import pytest

HEAVY = ("pybullet", "cv2", "matplotlib", "torch_geometric")


def test_import_diffhead_leaves_optional_dependencies_unloaded():
    code = (
        "import sys, diffhead\n"
        "assert diffhead.DiffusionHead and diffhead.VelocityCodec\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported by `import diffhead`: {out.stdout.strip()}"


@pytest.mark.parametrize(
    ("module", "extra", "code"),
    [
        ("cv2", "sim", "from diffhead.sim import TagBoard, TagDetector; TagDetector(TagBoard())"),
        (
            "pybullet",
            "sim",
            "from diffhead.sim import Camera, PyBulletScene, TagBoard; "
            "PyBulletScene(TagBoard(), Camera())",
        ),
    ],
)
def test_a_missing_extra_names_the_pip_install(module, extra, code):
    blocked = f"import sys; sys.modules[{module!r}] = None; {code}"
    res = subprocess.run([sys.executable, "-c", blocked], capture_output=True, text=True)
    assert res.returncode != 0
    assert f"pip install 'diffhead[{extra}]'" in res.stderr
