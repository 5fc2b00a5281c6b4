"""Claim checks: experiments that test a claim of the paper or of the docs (not speed), each run
as ``python -m experiments.NAME``; their summaries and per-seed numbers are in
experiments/results/."""
