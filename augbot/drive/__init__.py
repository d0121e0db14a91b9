"""The AlphaBot2 robot: its hardware through gpiozero, and the line-follow control law."""
