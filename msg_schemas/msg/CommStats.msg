# Monitor -> everyone, on /dcc/comm_stats: what was seen on the protocol topics for one step.
std_msgs/Header header

uint32 episode_id
uint32 step

uint32 requests
uint32 declines
uint32 replies
uint32 messages
uint64 bytes

# The (requester, receiver) pairs of the step, index-aligned.
uint16[] requester_ids
uint16[] receiver_ids
