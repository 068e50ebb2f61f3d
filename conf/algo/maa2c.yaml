# Multi-agent A2C (the paper's MAA2C): one on-policy update per 100-step batch.
name: maa2c
epochs: 1
minibatches: 1
