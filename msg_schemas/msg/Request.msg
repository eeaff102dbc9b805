# Round 1: agent `sender_id` -> agent `receiver_id`, on /agent_<receiver_id>/dcc/request.
# Every agent sends exactly one Request per FOV neighbour per step: with `requested` true it carries the
# sender's message e_i (256 float32); with `requested` false it is a decline notice with an empty vector,
# so a receiver knows, without sleeping, when it has heard from every neighbour that might request it.
std_msgs/Header header

uint32 episode_id
uint32 step
uint16 sender_id
uint16 receiver_id

bool requested
# Relative position pos_receiver - pos_sender (cells), the offset the receiver attends with.
int8 dx
int8 dy

uint16 MESSAGE_SIZE=256
float32[] message

# HMAC-SHA256 (first 16 bytes) of the fields above under the swarm key; empty when authentication is off.
uint8[] mac
