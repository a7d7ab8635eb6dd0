"""Learning the KNODE residual: datasets, offline training, online relearning."""
