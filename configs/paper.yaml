# The paper's method alone (Straka et al. 2011, §3) on the Table 1 frames: every addition of the
# default method off (pipeline.PAPER_OPTIONS). Compare with table1.yaml, the default method.
extends: table1.yaml
name: paper
method: paper
