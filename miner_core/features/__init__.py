"""Image understanding: backbones (DINO / DINOv2 ViTs and a weights-free stand-in), augmentation-pooled
global embeddings, shape clustering, co-part keypoints and foreground masks (paper Sec. 3.1-3.2)."""
