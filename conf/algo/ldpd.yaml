# LDPD, the paper's method: the MAA2C student distilled from the teacher (teacher=expert unless
# another teacher is chosen).
name: ldpd
epochs: 1
minibatches: 1
