"""Suite-wide set-up: the hypothesis profiles (``--hypothesis-profile ci|nightly|dev``)."""

from hypothesis import settings

from tests import hypothesis_profiles  # noqa: F401  (registers the profiles)

settings.load_profile("ci")
