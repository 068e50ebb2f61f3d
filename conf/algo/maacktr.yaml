# MAACKTR (Wu et al. 2017): the A2C objective, stepped with K-FAC natural gradients and a KL
# trust region (ldpd.students.kfac). K-FAC's own learning rate replaces lr / critic_lr.
name: maacktr
epochs: 1
minibatches: 1
kfac:
  lr: 0.25
  momentum: 0.9
  stat_decay: 0.99
  damping: 0.01
  kl_clip: 0.001
  Ts: 1
  Tf: 10
