"""The stability suite: every algorithm of core.settings.ALGORITHMS (except auto) on every
hard case of ``cases.py``.  Helpers shared by its test files live in ``harness.py``."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
