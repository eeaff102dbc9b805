# Agent -> simulator, on /agent_<id>/dcc/action: the action for step `step`.
std_msgs/Header header

uint32 episode_id
uint32 step
uint16 agent_id

uint8 UP=0
uint8 DOWN=1
uint8 LEFT=2
uint8 RIGHT=3
uint8 STAY=4
uint8 action

# Q values of the 5 actions, and the neighbours this agent requested this step (its scope C_i).
float32[] q_values
uint16[] requested_ids
# Neighbours that did not answer within the bounded wait (their replies were treated as absent).
uint16[] timed_out_ids
# Wall time the agent spent on this step, from observation received to action sent.
float32 compute_ms

# With the distributed shield: the policy's own action (`action` is the one the agents agreed on; -1 without
# that shield), and this agent's shield traffic of the step (messages and data bytes sent, rounds used).
int8 proposed_action -1
uint32 shield_messages
uint32 shield_bytes
uint16 shield_rounds

# HMAC-SHA256 (first 16 bytes) of the fields above under the swarm key; empty when authentication is off.
uint8[] mac
