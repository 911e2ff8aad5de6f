# Worlds under the ACL (deploy/zenoh/acl/): each world needs its own identity, which
# interchangeable Deployment pods cannot have, so here they are a StatefulSet whose pod
# world-acl-<i> is world w<i> and logs in as world-w<i>. Scale up to the number of
# identities provisioned (make_acl.py: w0..w7 by default):
#
#     kubectl -n slearn scale statefulset/world-acl --replicas=4
#
# Secrets (docs/security.md): `slearn-auth` holds make_acl.py's client configs
# (world-w0.json5, ...), `slearn-tls` holds ca.pem from make-certs.sh.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: world-acl
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world}
spec:
  serviceName: world-acl
  replicas: 2
  podManagementPolicy: Parallel
  selector:
    matchLabels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world-acl}
  template:
    metadata:
      labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: world-acl}
    spec:
      # The image's user (10001) reads the mounted secrets through their group.
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: world
          image: slearn
          command: ["sh", "-c", "i=${HOSTNAME##*-}; exec slearn world --config /etc/slearn/auth/world-w$i.json5 --world arm --id w$i"]
          volumeMounts:
            - {name: auth, mountPath: /etc/slearn/auth, readOnly: true}
            - {name: tls, mountPath: /etc/slearn/tls, readOnly: true}
          resources:
            requests: {cpu: "1", memory: "512Mi"}
            limits: {memory: "2Gi"}
          securityContext: {runAsNonRoot: true, allowPrivilegeEscalation: false}
      volumes:
        - name: auth
          secret: {secretName: slearn-auth, defaultMode: 288}  # 0440
        - name: tls
          secret: {secretName: slearn-tls, defaultMode: 288, items: [{key: ca.pem, path: ca.pem}]}
