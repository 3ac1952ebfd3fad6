"""`import diffhead` pulls in torch and numpy only: no simulator, vision, plotting or graph libs."""

import subprocess
import sys

HEAVY = ("pybullet", "cv2", "matplotlib", "torch_geometric")


def test_import_diffhead_leaves_optional_dependencies_unloaded():
    code = (
        "import sys, diffhead\n"
        "assert diffhead.DiffusionHead and diffhead.VelocityCodec\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"imported by `import diffhead`: {out.stdout.strip()}"
