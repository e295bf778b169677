"""System identification and model-discrepancy tools for the rotational pendulum twin."""
