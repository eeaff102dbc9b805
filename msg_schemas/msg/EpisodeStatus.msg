# Simulator -> everyone, on /dcc/status (reliable, transient local): the state after `step`.
std_msgs/Header header

uint32 episode_id
uint32 step
uint16 num_agents
uint32 max_steps

uint8 STARTING=0
uint8 RUNNING=1
uint8 SUCCEEDED=2
uint8 TIMED_OUT=3
uint8 ABORTED=4
uint8 state

uint16 agents_on_goal
# (requester, receiver) pairs the agents reported for the step just applied.
uint32 requests
# All request pairs the agents reported in this episode so far (a monitor drains until it has counted them).
uint32 episode_requests
# Agents whose action did not arrive before the step deadline (they stayed put this step).
uint16[] missing_ids
# Agents declared lost (no action for several consecutive steps).
uint16[] lost_ids
# Rewards of the step just applied, per agent.
float32[] rewards
