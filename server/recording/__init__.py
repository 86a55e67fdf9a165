"""Session recordings in MCAP (recorder, channels and schemas) and the replay of their gestures."""
