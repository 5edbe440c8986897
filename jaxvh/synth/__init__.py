"""The synthetic capture studio: mocap, skeleton, body, clothing, rendering, sequences."""
