#!/bin/sh
# The HUGSIM client that HUGSIM's closed_loop.py launches as `zsh <this script> <CUDA id> <episode folder>`
# (POSIX sh syntax, so zsh, bash and sh all run it): WA-JEPA, or any NAVSIM agent config. Point HUGSIM's
# base config at it (configs/sim/*_base.yaml: ltf_path or a new entry) and configure it with environment
# variables:
#   WAJEPA_CHECKPOINT    the agent's checkpoint (a Stage-2 checkpoint for WA-JEPA); unset for an agent
#                        without one (NAVSIM's constant_velocity_agent)
#   WAJEPA_AGENT_CONFIG  agent config name, default wa_jepa_agent_hugsim: agent/<name>.yaml of
#                        WAJEPA_CONFIG_DIR, of agent_configs/ in the repository, or of NAVSIM's devkit
#   WAJEPA_CONFIG_DIR    a hydra config folder with an agent/ group, searched first (optional)
#   WAJEPA_COMMAND       ground_truth (HUGSIM's command, the paper's protocol) or straight (LTF/DrivoR clients)
#   WAJEPA_SEED          sampling seed of step 0 (step k uses seed + k), default 0
#   WAJEPA_PYTHON        the Python of the environment with navsim_wajepa installed, default python
#   WAJEPA_DEVICE        torch device, default cuda (the CPU when there is none)
#   WAJEPA_OVERRIDES     agent config overrides, space-separated, e.g. "config.image_size=[32,64] config.blind=true"
# The client's log goes to <episode folder>/output.txt (HUGSIM redirects it); errors, a missing checkpoint
# included, are answered with None and written to <episode folder>/wajepa_client_errors.log.
if [ $# -lt 2 ]; then
  echo "usage: hugsim_client.sh <CUDA id> <episode folder>" >&2
  exit 2
fi
set -f  # the overrides are split on spaces, never globbed ([32,64] is not a file pattern)
set -- "$1" "$2" --agent-config "${WAJEPA_AGENT_CONFIG:-wa_jepa_agent_hugsim}" \
  --command "${WAJEPA_COMMAND:-ground_truth}" --seed "${WAJEPA_SEED:-0}" --device "${WAJEPA_DEVICE:-cuda}"
if [ -n "$WAJEPA_CHECKPOINT" ]; then set -- "$@" --checkpoint "$WAJEPA_CHECKPOINT"; fi
if [ -n "$WAJEPA_CONFIG_DIR" ]; then set -- "$@" --config-dir "$WAJEPA_CONFIG_DIR"; fi
cuda="$1" episode="$2"
shift 2
CUDA_VISIBLE_DEVICES="$cuda" exec "${WAJEPA_PYTHON:-python}" -m navsim_wajepa.closed_loop.hugsim "$episode" "$@" \
  $WAJEPA_OVERRIDES
