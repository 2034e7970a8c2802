"""hapticguide: predict the next 3 s of a person following a haptic robotic guide."""
