"""One contract suite for every `hal.Arm` backend."""
