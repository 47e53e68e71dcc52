"""Reproduces the paper's Fig. 4 (subject moving during initialization): reproduce_fig3.py --fig 4."""

import sys

sys.argv[1:1] = ["--fig", "4"]
from reproduce_fig3 import main  # noqa: E402

if __name__ == "__main__":
    main()
