"""``python -m fedrsu.algorithms``: list registered algorithms and their hyperparameters."""
from fedrsu.algorithm import algorithm_entry, algorithm_names


def main() -> None:
    for name in algorithm_names():
        entry = algorithm_entry(name)
        print(f"{name:<14} [{entry.kind}] {entry.paper}")
        for h in entry.hparams:
            print(f"    {h.name} = {h.default!r}: {h.doc}")


if __name__ == "__main__":
    main()
