"""Closed-loop simulator pieces: LQR + bicycle ego, IDM agents, nuPlan metrics and score.

Everything is a pure function of fixed-shape arrays (vmappable, no jit inside). The
settings (SimConfig and its parts, WorldConfig) are in dtpp_jax.config_sim, `Config.sim` and
`Config.world`.
"""
from dtpp_jax.sim.bicycle import EgoState, bicycle_step, center_box, initial_state, metric_row
from dtpp_jax.sim.idm import AgentPaths, IDMAgents, agent_boxes, agents_from_boxes, idm_step
from dtpp_jax.sim.tracker import reference_from_plan, track_step, tracker_commands

__all__ = ["EgoState", "bicycle_step", "center_box", "initial_state", "metric_row", "AgentPaths", "IDMAgents",
           "agent_boxes", "agents_from_boxes", "idm_step", "reference_from_plan", "track_step",
           "tracker_commands"]
