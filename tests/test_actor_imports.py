"""What training processes import: open3d through fedrsu.common.tuning.o3d (no Dash/Plotly; the viewer still loads on use), no OpenCV, no pandas."""
import subprocess
import sys


def _run(code: str) -> list[str]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.split()


def test_client_code_imports_open3d_without_the_web_viewer(tmp_path):
    """What importing the client code and reading a shard loads: not even open3d (the first CPU
    neighbour search or synthetic scene loads it, so a GPU node needs none; a CPU client actor
    loads it at start-up), no web viewer, no OpenCV (only data generation needs it) and no
    pandas (pyarrow's read_table / to_numpy would import it)."""
    import numpy as np

    from fedrsu.data.pairs import ScenePair
    from fedrsu.data.shards import write_shard

    pair = ScenePair("p0", np.ones((5, 3), np.float32), np.ones((6, 3), np.float32), flow=np.zeros((5, 3), np.float32),
                     tracked1=np.array([1, 0, 1, 1, 0], bool))
    path = write_shard(tmp_path / "s.parquet", [pair], client="c", split="test")
    got = _run("import sys, actors.client_actor, fedrsu.rsu.client, fedrsu.sceneflow.ops, fedrsu.data.sim.scene\n"
               "from fedrsu.data.shards import read_shard\n"
               f"s = read_shard({str(path)!r})\n"
               "assert s.pairs[0].tracked1.tolist() == [True, False, True, True, False], s.pairs[0].tracked1\n"
               "print(*[m in sys.modules for m in ('open3d', 'dash', 'plotly', 'IPython', 'cv2', 'pandas')])")
    assert got == ["False", "False", "False", "False", "False", "False"]


def test_the_viewer_loads_on_first_use_and_works():
    got = _run("import sys\n"
               "from fedrsu.common.tuning.o3d import open3d as o3d\n"
               "pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector([[0, 0, 0], [1, 1, 1]]))\n"
               "fig = o3d.visualization.get_plotly_fig([pcd])\n"
               "print('dash' in sys.modules, type(fig).__name__, len(fig.data[0].x))\n"
               "print(o3d.visualization.draw_plotly.__module__)")
    assert got == ["True", "Figure", "2", "open3d.visualization.draw_plotly"]


def test_models_and_losses_import_without_open3d():
    """open3d is loaded by the first CPU neighbour search (fedrsu.common.tuning.o3d.load_open3d), not
    by importing the math: with open3d unimportable, the models, losses and ops still import."""
    got = _run("import sys\n"
               "class NoOpen3d:\n"
               "    def find_spec(self, name, path=None, target=None):\n"
               "        if name == 'open3d' or name.startswith('open3d.'):\n"
               "            raise ImportError('open3d is blocked in this test')\n"
               "sys.meta_path.insert(0, NoOpen3d())\n"
               "import fedrsu.sceneflow.backbones, fedrsu.sceneflow.losses, fedrsu.sceneflow.ops\n"
               "from fedrsu.sceneflow.backbones import build_backbone\n"
               "build_backbone('flowstep3d', 'tiny')\n"
               "try:\n"
               "    import torch; fedrsu.sceneflow.ops.knn(torch.zeros(1, 100, 3), torch.zeros(1, 100, 3), 1)  # above auto's dense kNN\n"
               "except ImportError as exc:\n"
               "    print('search-needs-open3d', 'open3d' in sys.modules)\n")
    assert got == ["search-needs-open3d", "False"]
