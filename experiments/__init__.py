"""Experiment scripts: the scenarios and studies that the ``rfjax`` command runs."""
