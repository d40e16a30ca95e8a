"""GATs training (tools): data from synthetic objects mapped by the pipeline, and the training loop."""
