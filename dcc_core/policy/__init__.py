"""The DCC policy as robots and evaluation use it: one import for the pieces below.

- :mod:`dcc_core.policy.per_agent`: the per-agent decision step (``propose`` / ``answer`` / ``decide``) as
  TorchScript kernels, :class:`DCCPolicy`, and :func:`configure_determinism`;
- :mod:`dcc_core.policy.file`: the policy file (``export_policy``, ``load_policy``, :class:`Policy`);
- :mod:`dcc_core.policy.weight_sharing`: one memory-mapped copy of the weights per machine;
- :mod:`dcc_core.policy.reference_step`: :func:`per_agent_step`, the swarm's step in one process;
- :mod:`dcc_core.policy.checkpoint`: the authors' state_dict format (``load_any_policy``).
"""

from dcc_core.policy.checkpoint import load_any_policy
from dcc_core.policy.file import (
    METADATA_FILE,
    POLICY_FORMAT,
    POLICY_FORMAT_VERSION,
    POLICY_METHODS,
    Policy,
    export_policy,
    load_policy,
    policy_metadata,
    script_policy,
)
from dcc_core.policy.per_agent import DCCPolicy, KernelWeights, configure_determinism
from dcc_core.policy.reference_step import per_agent_step

__all__ = ["METADATA_FILE", "POLICY_FORMAT", "POLICY_FORMAT_VERSION", "POLICY_METHODS", "DCCPolicy", "KernelWeights",
           "Policy", "configure_determinism", "export_policy", "load_any_policy", "load_policy", "per_agent_step",
           "policy_metadata", "script_policy"]
