# The comparison method (paper 5.1): object masks + Graspability over the whole part +
# hole detection (the most visible hole inside the part's mask). Needs object masks.
method: baseline
