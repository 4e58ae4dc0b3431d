# The learner service (PPO, torch: the dorl-runtime:learner image, built with
# --build-arg EXTRAS=[learner]). Async: drones never wait for it; it updates on every
# learner.envs episodes it has whole, publishes each version and keeps serving the latest after
# the last one (delete the job then). Its run folder (train.csv, eval.csv, checkpoint.pt,
# policy.npz) is on the dorl-runs volume. --resume-if-present: a learner that crashed and is
# restarted (the Job's OnFailure policy) resumes from the checkpoint it wrote after its last
# update and re-publishes that version; the drones fly on with the weights they hold meanwhile.
apiVersion: batch/v1
kind: Job
metadata:
  name: dorl-learner
spec:
  backoffLimit: 6
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: learner
          image: dorl-runtime:learner
          args: ["learner", "--connect", "tcp/dorl-router:7447", "--swarm", "train", "--set", "drones=16",
                 "--episodes", "5000", "--out", "/runs/do-rl-swarm", "--resume-if-present"]
          envFrom:
            - secretRef: { name: dorl-swarm-credentials }
          volumeMounts:
            - { name: runs, mountPath: /runs }
          resources:
            requests: { cpu: "1", memory: 1Gi }
      volumes:
        - name: runs
          persistentVolumeClaim: { claimName: dorl-runs }
