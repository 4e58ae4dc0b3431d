# The learner service (PPO, torch: the dorl-runtime:learner image, built with
# --build-arg EXTRAS=[learner]). Async: drones never wait for it; it updates on every
# learner.envs episodes it has whole, publishes each version and keeps serving the latest after
# the last one (delete the job then). Its run folder (train.csv, eval.csv, checkpoint.pt,
# policy.npz) is on the dorl-runs volume. A Job, not a Deployment: the learner refuses to start
# over a run folder without --resume, and --resume refuses an empty one, so after a crash
# re-create the job with --resume added (the run goes on from its checkpoint).
apiVersion: batch/v1
kind: Job
metadata:
  name: dorl-learner
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: learner
          image: dorl-runtime:learner
          args: ["learner", "--connect", "tcp/dorl-router:7447", "--swarm", "train", "--set", "drones=16",
                 "--episodes", "5000", "--out", "/runs/do-rl-swarm"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
          volumeMounts:
            - { name: runs, mountPath: /runs }
          resources:
            requests: { cpu: "1", memory: 1Gi }
      volumes:
        - name: runs
          persistentVolumeClaim: { claimName: dorl-runs }
