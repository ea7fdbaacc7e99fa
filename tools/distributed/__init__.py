"""Running evvo's work on several processes or machines: Ray tasks, torch.distributed."""
