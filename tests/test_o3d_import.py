"""open3d comes in through fedrsu.o3d: no Dash/Plotly (nor OpenCV) in the processes that train; the viewer still loads on use."""
import subprocess
import sys


def _run(code: str) -> list[str]:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.split()


def test_client_code_imports_open3d_without_the_web_viewer():
    got = _run("import sys, actors.client_actor, fedrsu.client, fedrsu.ops, fedrsu.data.scene\n"
               "print(*[m in sys.modules for m in ('open3d', 'dash', 'plotly', 'IPython', 'cv2')])")
    assert got == ["True", "False", "False", "False", "False"]  # OpenCV too: only data generation needs it


def test_the_viewer_loads_on_first_use_and_works():
    got = _run("import sys\n"
               "from fedrsu.o3d import open3d as o3d\n"
               "pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector([[0, 0, 0], [1, 1, 1]]))\n"
               "fig = o3d.visualization.get_plotly_fig([pcd])\n"
               "print('dash' in sys.modules, type(fig).__name__, len(fig.data[0].x))\n"
               "print(o3d.visualization.draw_plotly.__module__)")
    assert got == ["True", "Figure", "2", "open3d.visualization.draw_plotly"]
