"""Volt-var optimisation: the surrogate embedded in an LP / big-M MILP, and its stages."""
