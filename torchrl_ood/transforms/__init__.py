"""TorchRL transforms: OOD monitoring and perturbations."""
