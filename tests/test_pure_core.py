"""The core package imports and runs with ray and mlflow unavailable (DESIGN.md section 2)."""
import subprocess
import sys
import textwrap


def test_fedrsu_imports_and_runs_with_ray_and_mlflow_blocked(tmp_path):
    script = textwrap.dedent(
        """
        import importlib, pkgutil, sys

        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("ray", "mlflow"):
                    raise ImportError(f"{name} is blocked in this test")
                return None

        sys.meta_path.insert(0, Block())
        import fedrsu
        names = [m.name for m in pkgutil.walk_packages(fedrsu.__path__, "fedrsu.")]
        assert "fedrsu.sweep" in names
        for name in names:
            if name != "fedrsu.sweep":
                importlib.import_module(name)
        from fedrsu.config import config_from_dict
        from fedrsu.runs.in_process import in_process_experiment
        cfg = config_from_dict({"data": {"clients": ["ips300/PC1"], "unseen_clients": [], "num_points": 128},
                                "fl": {"rounds": 1}, "train": {"batch_size": 2}})
        metrics = in_process_experiment(cfg).run()[-1]
        assert metrics["seen/epe3d"] > 0
        assert not any(m.split(".")[0] in ("ray", "mlflow") for m in sys.modules)
        print("imported", len(names) - 1, "modules")
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "imported" in out.stdout
