"""Constants of the communication protocol, shared by the network, the policy file, evaluation and the
ROS nodes. Plain Python (no torch), so that light tools and launchers can import them."""

# How agents choose whom to request (docs/reference.md, "One decision step"): the decision causal unit,
# the two nearest neighbours in view (the paper's RR-N2 baseline), or nobody.
COMM_MODES = ("dcc", "rr-n2", "none")
RR_NUM_NEIGHBOURS = 2
# The network's hidden state; every request and reply message is one such vector.
HIDDEN_SIZE = 256
