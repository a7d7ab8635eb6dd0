"""The paper's experiments: closed-loop flights, the estimation test, studies and plots."""
