"""A photorealistic-enough iPhone simulator: box scenes, a ray-casting renderer, sensor models."""
