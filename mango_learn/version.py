"""The version of mango_learn (recorded in every run's config.json and expert.pt)."""

__version__ = "0.1.0"
