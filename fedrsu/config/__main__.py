"""``python -m fedrsu.config``: every numeric config key, its type and its allowed range."""
from fedrsu.common.configtools import range_table
from fedrsu.config.schema import ExperimentConfig

if __name__ == "__main__":
    for key, kind, rng in range_table(ExperimentConfig):
        print(f"{key:<36} {kind:<6} {rng}")
