"""Helpers the tests import: `from tests.helpers.tiny_runs import make_tiny_run`."""
