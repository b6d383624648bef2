"""reach-stack: learn to reach from pixels in simulation, deploy through one HAL to sim or CAN arms.

Importing this package registers the gymnasium environment `reach_stack/Reach-v0`:

    import gymnasium, reach_stack
    env = gymnasium.make("reach_stack/Reach-v0", robot="puma560")
"""

import gymnasium

ENV_ID = "reach_stack/Reach-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point="reach_stack.env:ReachEnv")

__all__ = ["ENV_ID"]
