"""Property tests draw the same examples on every run (hypothesis `derandomize`), so a red run
is a change's doing, not a fresh random draw on the CI box. `HYPOTHESIS_PROFILE=explore` draws
new examples; a counterexample found that way is fixed and pinned as a test of its own (see
tests/test_geometry.py)."""

import os

from hypothesis import settings

settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))
