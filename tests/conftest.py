"""Shared test settings: hypothesis profiles sized for a 2-core CI machine."""

import os

from hypothesis import HealthCheck, settings

settings.register_profile("ci", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=1000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# schemathesis' pytest plugin blanks Hypothesis' failing examples in every process ("x=,"): put them back.
from tests.hypothesis_printer import restore as _restore_hypothesis_printer  # noqa: E402

_restore_hypothesis_printer()
