"""Rule-based baseline planners: IDM along the route centreline and a PDM-Closed-style planner.

Both work on one Scene in the ego frame (rear axle at the origin, heading 0), are pure JAX
with fixed shapes (vmap over scenes, jit by the caller) and return 80 poses (x, y, heading)
of the rear axle at t = 0.1 .. 8.0 s. Their settings: dtpp_jax.config_eval.BaselineConfig
(`Config.baselines`).

  path_geometry.py  path lookups and the route centreline (the scene path that follows the
                    route lanes, as PDM-Closed follows its route's centreline)
  idm.py            constant-velocity agent forecasts, the IDM rollout, idm_plan
  pdm.py            PDM-Closed: proposals, their LQR + bicycle simulation, scoring with
                    dtpp_jax.sim.metrics, pdm_closed_plan
"""
from dtpp_jax.eval.baselines.idm import (AgentForecast, Centreline, IDMRollout, Proposal,
                                         agent_types, centreline, ego_speed, forecast_agents,
                                         idm_plan, idm_rollout, leader_gap, red_light_station,
                                         start_on_path, target_speed_limit)
from dtpp_jax.eval.baselines.path_geometry import (coarse_samples, lateral_profile, on_lanes,
                                                   path_pose, path_usable, project_on_path,
                                                   route_centreline, route_coverage)
from dtpp_jax.eval.baselines.pdm import (PDMResult, centreline_strips, forecast_objects, initial_ego_state,
                                         pdm_closed_plan, pdm_proposal_grid, proposal_rollout,
                                         relative_progress, scene_metric_map, score_proposals,
                                         simulate_proposal)

__all__ = ["AgentForecast", "Centreline", "IDMRollout", "PDMResult", "Proposal",
           "agent_types", "centreline", "coarse_samples", "ego_speed", "forecast_agents",
           "forecast_objects", "idm_plan", "idm_rollout", "initial_ego_state", "lateral_profile",
           "leader_gap", "on_lanes", "path_pose", "path_usable", "pdm_closed_plan",
           "pdm_proposal_grid", "project_on_path", "proposal_rollout", "red_light_station",
           "relative_progress", "route_centreline", "route_coverage", "scene_metric_map",
           "centreline_strips",
           "score_proposals", "simulate_proposal", "start_on_path", "target_speed_limit"]
