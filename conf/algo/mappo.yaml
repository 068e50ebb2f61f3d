# MAPPO (Yu et al. 2022): clipped surrogate, several epochs over each batch.
name: mappo
epochs: 4
minibatches: 1
clip_epsilon: 0.2
normalize_advantage: true
