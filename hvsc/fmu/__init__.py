"""FMI 2.0 co-simulation: the plant exported as an FMU, controller FMUs in the loop."""
