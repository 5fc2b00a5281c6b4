"""`make demo`: the whole chain on simulated bags, from nothing to a report.

Runs the commands a person would type (printed as they run, so they can be copied), skipping
steps whose outputs are already there with the same settings, then writes ``demo/report.md``.
"""
