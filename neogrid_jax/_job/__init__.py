"""The main job, `neogrid reproduce`: its specification, cache, stages, report and plots."""
