# rs-tune input: Example 1 of Ford (DSTO-TR-0764). The filter assumes A = 0.9, D = 1.2;
# the true plant is one of three equally likely models (Table 2). Run:
#   rs-tune config/tune_example1.yaml -o rs_tune_params.yaml --plot rs_tune.png
assumed: {A: 0.9, B: 1.0, C: 1.0, D: 1.2}
models:
  - {name: A=0.8, probability: 1, A: 0.8, B: 1.0, C: 1.0, D: 1.0}
  - {name: A=0.9, probability: 1, A: 0.9, B: 1.0, C: 1.0, D: 1.0}
  - {name: A=1.0, probability: 1, A: 1.0, B: 1.0, C: 1.0, D: 1.0}
# Instead of a list, intervals of uncertain parameters, sampled uniformly:
# uncertain:
#   base: {A: 0.9, B: 1.0, C: 1.0, D: 1.0}
#   A: {low: 0.8, high: 1.0}
#   count: 30
#   seed: 0
Q: 1.0
filter: {x0: 0.0, P0: 1.0}
plant: {x0: 0.0}
T: 1000
seeds: 400
theta: {points: 21, max: auto, margin: 0.98}
