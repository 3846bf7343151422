"""Benchmarks of scanclean against its peers (Open3D, CGAL): commands, not tests.

* ``python -m bench.quality`` — accuracy on synthetic shapes with analytic truth and on the
  raw Stanford bunny scans against ``bun_zipper.ply``.
* ``python -m bench.speed`` — wall time per stage, points/s and peak RSS at several sizes.
* ``python -m bench.shapes --self-check`` — checks the exact point-to-mesh distance.

Each command prints aligned tables and writes JSON to ``bench/results/`` (git-ignored).
See ``bench/README.md``.
"""
