# vigraph batch examples/batch_matrix.yaml --out /tmp/batch
# Every dataset x every back-end x every seed: a simulated dataset is made once per seed, a
# dataset on disk (`path:`) is run once. Each `set:` holds --set overrides. The layout of --out
# and the reports: `vigraph batch --help`.
datasets:
  - name: circle
    simulate: {scenario: msckf-circle, duration: 20, set: [camera.pixel_noise=0.5]}
  - name: circle-1px
    simulate: {scenario: msckf-circle, duration: 20, set: [camera.pixel_noise=1.0]}
  # - name: v201                    # a replay of a ground-truth file
  #   simulate: {scenario: "replay:path/to/V2_01_easy.txt", duration: 30}
  # - name: v101                    # a recording on disk (seeds do not apply)
  #   path: path/to/V1_01_easy
backends:
  - {name: isam2, backend: smoother, set: [smoother.mode=isam2]}
  - {name: msckf, backend: msckf}
  - {name: msckf-pure, backend: msckf, set: [msckf.max_slam=0]}
seeds: [0, 1, 2]
set: [init.pixel_noise=0.5, smoother.pixel_noise=0.5, msckf.pixel_noise=0.5]   # every run
align: posyaw                       # the reports' trajectory alignment
