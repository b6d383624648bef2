"""The parts of the training loop (`reach_stack.train.Trainer.run_training`): the evaluation during training,
the success-threshold curriculum, the best-checkpoint bar and the run clock."""
