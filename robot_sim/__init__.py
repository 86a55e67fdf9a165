"""The simulated robot process: a client of ``server``'s wire, models and real-time parts."""
