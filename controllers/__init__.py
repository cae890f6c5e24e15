"""Controllers: the scripted baseline, and (later) MAPPO policies and the safety layers."""
