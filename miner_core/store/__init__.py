"""Object storage for meshes, thumbnails, masks and images: a local folder or S3, chosen by URL scheme."""
