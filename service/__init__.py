"""Continuum Fleet: what plans and watches (mission server, planner, certificate)."""
