"""Tools: viewers and the like (the Foxglove mirror shared by the live view and the recorder)."""
