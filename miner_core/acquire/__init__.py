"""Image acquisition: sources (folder, URL lists, text prompts) and a safe, resumable downloader."""
