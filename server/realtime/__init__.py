"""Real-time building blocks shared by the coaching service and the robot simulator."""

from server.realtime.deadline import DeadlineLoop
from server.realtime.priority import set_realtime_priority

__all__ = ["DeadlineLoop", "set_realtime_priority"]
