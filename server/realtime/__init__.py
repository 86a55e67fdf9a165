"""Real-time building blocks shared by the coaching service and the robot simulator."""

from server.realtime.deadline import DeadlineLoop

__all__ = ["DeadlineLoop"]
