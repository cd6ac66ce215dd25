"""Benchmarks (``ringlocd bench ...``): where speed and accuracy targets are measured.

Tests check behaviour; these measure figures on a simulated suite and report them with the targets
of the issues they belong to.
"""
