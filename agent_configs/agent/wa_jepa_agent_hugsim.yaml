# WA-JEPA as the zero-shot HUGSIM client (scripts/hugsim_client.sh; navsim_wajepa/closed_loop/hugsim.py):
# the same model and checkpoint as wa_jepa_agent. HUGSIM asks for a plan every 0.25 s; the client keeps
# every step and feeds the 4 history frames at 0.5 s (steps k, k-2, k-4, k-6; the first repeated at the
# start), maps CAM_FRONT_LEFT/FRONT/FRONT_RIGHT/BACK to cam_l0/f0/r0/b0 (BACK is black on Waymo and
# KITTI-360), takes the ego poses from info['ego_box'], the command from info['command'] (or fixed
# straight), samples one seed per step (seed + step) and answers 8 waypoints (right, forward) at 0.5 s.
defaults:
  - wa_jepa_agent
  - _self_

config: {}                      # the episode's seed is config.seed (default 0): agent.config.seed=N
