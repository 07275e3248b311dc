"""Hypothesis profiles for the suite (registered by ``tests/conftest.py``).

- ``ci`` (the default): random examples, hypothesis's usual 100 per test, no deadline.
- ``nightly``: ten times the examples (``pytest --hypothesis-profile nightly``).
- ``dev``: a tenth, for a quick look while editing.
- ``mutation``: a fifth, derandomised, so that every mutant meets the same examples,
  and no shrinking (a failure is all a mutation run needs to know): ``mutmut run``
  (``pyproject.toml``) and ``bench/mutants.py``.

Expensive planner properties ask for their own count with :func:`examples`, which
scales it with the profile in force.
"""

from __future__ import annotations

from hypothesis import HealthCheck, Phase, settings

BASE_EXAMPLES = 100

settings.register_profile("ci", max_examples=BASE_EXAMPLES, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("nightly", parent=settings.get_profile("ci"),
                          max_examples=10 * BASE_EXAMPLES)
settings.register_profile("dev", parent=settings.get_profile("ci"),
                          max_examples=BASE_EXAMPLES // 10)
settings.register_profile("mutation", parent=settings.get_profile("ci"),
                          max_examples=BASE_EXAMPLES // 5, derandomize=True, database=None,
                          phases=(Phase.explicit, Phase.reuse, Phase.generate))


def examples(n: int) -> int:
    """``n`` examples under ``ci``, scaled like ``max_examples`` under any other profile."""
    return max(1, round(n * settings().max_examples / BASE_EXAMPLES))
