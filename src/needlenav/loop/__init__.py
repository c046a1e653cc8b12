"""The closed loop (CONTRACTS §6): plan, insert, track, estimate the full pose, steer, replan.

Modules: :mod:`.path` (the path being followed), :mod:`.controller` (the path-following
law and its inversion to segment lengths), :mod:`.strategies` (the five strategies),
:mod:`.replan` (when and how to replan), :mod:`.insertion` (the episode), :mod:`.outputs`
(its files). It sits above planning and estimation (which know nothing of it) and below
the commands, the benches and the report.
"""
