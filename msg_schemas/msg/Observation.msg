# Simulator -> one agent: everything the agent may know at step `step`.
# Published on /agent_<id>/dcc/observation (reliable, keep last 4).
std_msgs/Header header

uint32 episode_id
uint32 step
uint16 agent_id

# Field of view, a (6, 9, 9) boolean tensor flattened in C order (channel, row, column):
# ch0 other agents, ch1 obstacles (off-map reads 0), ch2..5 DHC heuristic (up, down, left, right).
uint8 FOV_CHANNELS=6
uint8 FOV_SIZE=9
uint8[] fov

# Grid cells are (x, y) = (row, column) of the simulator's OccupancyGrid.
int32 cell_x
int32 cell_y
int32 goal_x
int32 goal_y

# Previous action 0 up, 1 down, 2 left, 3 right, 4 stay; -1 before the first step.
int8 previous_action

# Agents inside the field of view, ascending id, with offsets (neighbour - self) in cells.
uint16[] neighbor_ids
int8[] neighbor_dx
int8[] neighbor_dy

# Agents the simulator has declared lost (no action for several steps): nobody waits for their messages.
# Carried here, not only in /dcc/status, so an agent needs one message per step to start it.
uint16[] lost_ids

# HMAC-SHA256 (first 16 bytes) of the fields above under the swarm key; empty when authentication is off.
uint8[] mac
