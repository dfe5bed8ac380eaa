#!/bin/sh
# The WA-JEPA client that HUGSIM's closed_loop.py launches as `zsh <this script> <CUDA id> <episode folder>`
# (POSIX sh syntax, so zsh, bash and sh all run it). Point HUGSIM's base config at it
# (configs/sim/*_base.yaml: ltf_path or a new entry) and configure it with environment variables:
#   WAJEPA_CHECKPOINT    Stage-2 checkpoint (required)
#   WAJEPA_AGENT_CONFIG  agent config name, default wa_jepa_agent_hugsim (agent_configs/agent/ in the repository)
#   WAJEPA_COMMAND       ground_truth (HUGSIM's command, the paper's protocol) or straight (LTF/DrivoR clients)
#   WAJEPA_SEED          sampling seed of step 0 (step k uses seed + k), default 0
#   WAJEPA_PYTHON        the Python of the environment with navsim_wajepa installed, default python
#   WAJEPA_DEVICE        torch device, default cuda (the CPU when there is none)
#   WAJEPA_OVERRIDES     agent config overrides, space-separated, e.g. "config.image_size=[32,64] config.blind=true"
# The client's log goes to <episode folder>/output.txt (HUGSIM redirects it); errors are answered with
# None and written to <episode folder>/wajepa_client_errors.log.
if [ -z "$WAJEPA_CHECKPOINT" ]; then
  echo "hugsim_client.sh: set WAJEPA_CHECKPOINT to a Stage-2 checkpoint" >&2
  exit 2
fi
if [ $# -lt 2 ]; then
  echo "usage: hugsim_client.sh <CUDA id> <episode folder>" >&2
  exit 2
fi
set -f  # the overrides are split on spaces, never globbed ([32,64] is not a file pattern)
CUDA_VISIBLE_DEVICES="$1" exec "${WAJEPA_PYTHON:-python}" -m navsim_wajepa.closed_loop.hugsim "$2" \
  --checkpoint "$WAJEPA_CHECKPOINT" --agent-config "${WAJEPA_AGENT_CONFIG:-wa_jepa_agent_hugsim}" \
  --command "${WAJEPA_COMMAND:-ground_truth}" --seed "${WAJEPA_SEED:-0}" --device "${WAJEPA_DEVICE:-cuda}" \
  $WAJEPA_OVERRIDES
