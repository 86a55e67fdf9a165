"""Robot models (Pinocchio) and demonstrations: the bottom layer that the engine, the service
and the simulator all import (docs/architecture.md, "Layers")."""
