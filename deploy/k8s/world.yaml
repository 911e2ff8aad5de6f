# The World workers. Under the ACL a world may only use the keys of its own id and logs in
# with that id's identity, so each world is its own Deployment of one pod that mounts its
# own Secret (slearn-world-w<i>, made by `make_acl.py secrets`) and nobody else's: pods of
# one template would all have to mount every world's password. Recreate: never two pods
# of one world at once (they would answer each other's commands). More worlds: copy a
# block and change its id (w0..w7 are provisioned; more with make_acl.py --worlds).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: world-w0
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world, slearn/world: w0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world, slearn/world: w0}
    spec:
      automountServiceAccountToken: false
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: world
          image: slearn
          args: ["world", "--config", "/etc/slearn/auth/world-w0.json5", "--world", "arm", "--id", "w0"]
          volumeMounts:
            - {name: auth, mountPath: /etc/slearn/auth, readOnly: true}
            - {name: tls, mountPath: /etc/slearn/tls, readOnly: true}
          resources:
            requests: {cpu: "1", memory: "512Mi"}
            limits: {memory: "2Gi"}
          securityContext: {runAsNonRoot: true, allowPrivilegeEscalation: false}
      volumes:
        - name: auth
          secret: {secretName: slearn-world-w0, defaultMode: 288}  # 0440
        - name: tls
          configMap: {name: slearn-ca, defaultMode: 292}  # 0444: the CA certificate is public
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: world-w1
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world, slearn/world: w1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world, slearn/world: w1}
    spec:
      automountServiceAccountToken: false
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: world
          image: slearn
          args: ["world", "--config", "/etc/slearn/auth/world-w1.json5", "--world", "arm", "--id", "w1"]
          volumeMounts:
            - {name: auth, mountPath: /etc/slearn/auth, readOnly: true}
            - {name: tls, mountPath: /etc/slearn/tls, readOnly: true}
          resources:
            requests: {cpu: "1", memory: "512Mi"}
            limits: {memory: "2Gi"}
          securityContext: {runAsNonRoot: true, allowPrivilegeEscalation: false}
      volumes:
        - name: auth
          secret: {secretName: slearn-world-w1, defaultMode: 288}  # 0440
        - name: tls
          configMap: {name: slearn-ca, defaultMode: 292}  # 0444: the CA certificate is public
