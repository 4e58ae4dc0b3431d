# The training trigger: commands the 5000 episodes the learner waits for (seeds 0..4999 of the
# train split, numbered from the wall clock) and prints the communication by kind, transitions
# and weights included. Not `dorl train`'s seed sequence: for a policy equal to `dorl train`'s,
# array for array, run `dorl swarm train --sync` on one machine.
apiVersion: batch/v1
kind: Job
metadata:
  name: dorl-swarm-train
spec:
  backoffLimit: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: trigger
          image: dorl-runtime:latest
          args: ["swarm", "fly", "--connect", "tcp/dorl-router:7447", "--swarm", "train",
                 "--agents", "16", "--seeds", "5000", "--ready-timeout", "900", "--json"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
