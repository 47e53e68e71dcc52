"""Safety: the limits every target obeys, in simulation and on a real vehicle."""
