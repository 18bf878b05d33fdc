"""Learning and judging policies: training, greedy evaluation, the world alone (`simulate`),
shipping and comparing agents, and the PettingZoo adapter other libraries train on."""
