"""The live view: Foxglove WebSocket server of the running system (liveview.py)."""
