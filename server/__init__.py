"""dmp-coach: coach a robot's rhythmic movement online by pointing."""

__version__ = "0.1.0"
