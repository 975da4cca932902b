import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from l2v_training.cli import main  # noqa: E402

main()
