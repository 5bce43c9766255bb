"""Benchmarks: ``python -m bench [NAME ...]`` runs ``bench/bench_<NAME>.py``.

Each module defines ``run(quick: bool) -> list[dict]``; rows are printed as a
table and written to ``bench/results/<NAME>.json`` with machine facts.
"""
