"""Citations of official code name files that exist at the pinned commit.

The docs and presets cite the official implementations as ``path/file.py:lines``. The line
numbers are checked by reading them; this test catches a path that is wrong or incomplete (a
file cited without its folder, a renamed file), against the file list of the pinned commit.
"""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# enriccorona/LVD at ac3f535 (docs/methods/lvd.md): its Python files and README
LVD_FILES = frozenset([
    "README.md", "data/__init__.py", "data/custom_dataset_data_loader.py", "data/dataset.py", "data/images_SMPL.py",
    "data/overfit_demo_image_SMPL.py", "data/voxels_MANO.py", "data/voxels_SMPL.py", "models/IPNet_voxels_MANO.py",
    "models/IPNet_voxels_SMPL.py", "models/LVD_images_SMPL.py", "models/LVD_images_wmask_SMPL.py",
    "models/LVD_voxels_MANO.py", "models/LVD_voxels_SMPL.py", "models/__init__.py", "models/models.py",
    "networks/HGFilters.py", "networks/LVD_images.py", "networks/LVD_voxels.py", "networks/__init__.py",
    "networks/geometry.py", "networks/net_util.py", "networks/networks.py", "options/__init__.py",
    "options/base_options.py", "options/test_options.py", "options/train_options.py", "test_LVD_3Dscans.py",
    "test_LVD_MANO.py", "test_LVD_images.py", "test_LVD_images_mediapipe.py", "train.py", "utils/SMPL.py",
    "utils/__init__.py", "utils/contactutils.py", "utils/data_utils.py", "utils/evaluation_metrics.py",
    "utils/fitting_utils.py", "utils/glRenderer.py", "utils/image_fitting.py", "utils/plots.py", "utils/prior.py",
    "utils/projection.py", "utils/render_utils.py", "utils/sdf.py", "utils/shaders/framework.py",
    "utils/tb_visualizer.py", "utils/util.py", "utils/util_smpl.py",
])
# the files that cite LVD's code and no other project's
LVD_CITERS = ["docs/methods/lvd.md", "avatarbench/methods/presets/lvd.yaml", "avatarbench/methods/lvd.py",
              "avatarbench/methods/lvd_image.py", "avatarbench/methods/nn/voxel_encoder.py",
              "avatarbench/methods/nn/vertex_descent.py", "avatarbench/methods/pose_prior.py",
              "avatarbench/methods/body_fitting.py"]
# a cited file with lines: a path of word characters and slashes, ".py" or ".md", then ":<digit>"
CITATION = re.compile(r"(?<![\w/.-])((?:[\w-]+/)*[\w-]+\.(?:py|md)):\d")


def _citations(path: str) -> list[tuple[int, str]]:
    lines = (ROOT / path).read_text().splitlines()
    return [(i + 1, m.group(1)) for i, line in enumerate(lines) for m in CITATION.finditer(line)]


@pytest.mark.parametrize("path", LVD_CITERS)
def test_every_cited_lvd_file_exists_at_the_pinned_commit(path):
    wrong = [f"{path}:{line}: {cited}" for line, cited in _citations(path) if cited not in LVD_FILES]
    assert not wrong, "cited files that enriccorona/LVD at ac3f535 does not have:\n" + "\n".join(wrong)


def test_the_citation_pattern_finds_paths_and_not_their_tails():
    text = "see `models/LVD_voxels_SMPL.py:61` and test_LVD_3Dscans.py:40-45, not LVD_voxels_SMPL.py alone"
    assert [m.group(1) for m in CITATION.finditer(text)] == ["models/LVD_voxels_SMPL.py", "test_LVD_3Dscans.py"]
    assert [m.group(1) for m in CITATION.finditer("# LVD_voxels_SMPL.py:136-141")] == ["LVD_voxels_SMPL.py"]
