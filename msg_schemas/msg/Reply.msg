# Round 2: agent `sender_id` answers a Request of agent `receiver_id`, on /agent_<receiver_id>/dcc/reply.
# Carries the replier's updated message e1_j (256 float32).
std_msgs/Header header

uint32 episode_id
uint32 step
uint16 sender_id
uint16 receiver_id

# Relative position pos_receiver - pos_sender (cells).
int8 dx
int8 dy

uint16 MESSAGE_SIZE=256
float32[] message

# HMAC-SHA256 (first 16 bytes) of the fields above under the swarm key; empty when authentication is off.
uint8[] mac
