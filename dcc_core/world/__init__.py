"""The classical MAPF grid world: the grid's geometry (``grid``) and the world's rules (``mapf``).

Imports nothing else of dcc_core: every other package builds on it.
"""
