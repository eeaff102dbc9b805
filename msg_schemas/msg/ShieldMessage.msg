# Agent -> agent, on /agent_<receiver>/dcc/shield: one message of the distributed shield's rounds
# (dcc_core.distributed_shield): announce views, an intent, or a commit, for step `step`.
std_msgs/Header header

uint32 episode_id
uint32 step
uint16 sender_id
uint16 receiver_id

uint8 ANNOUNCE=0
uint8 INTENT=1
uint8 COMMIT=2
uint8 kind
uint8 round

# The round's content, as dcc_core.distributed_shield.encode_payload writes it.
uint8[] data

# HMAC-SHA256 (first 16 bytes) of the fields above under the swarm key; empty when authentication is off.
uint8[] mac
