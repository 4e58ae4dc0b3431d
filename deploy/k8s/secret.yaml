# The swarm's credentials, in one place: the router accepts only this user/password, and every
# agent and trigger presents it. Replace the password before applying.
apiVersion: v1
kind: Secret
metadata:
  name: dorl-swarm-credentials
type: Opaque
stringData:
  DORL_ZENOH_USER: dorl
  DORL_ZENOH_PASSWORD: change-me
