# The Zenoh router (the embedded router of the slearn image) with TLS, a password per
# identity and the ACL (deploy/zenoh/acl/router-acl.json5; zenohd reads the same file).
# Every other pod connects to the Service `router`:7447 with its own identity's config.
# It mounts the CA (ConfigMap slearn-ca), its own key and the password dictionary (Secret
# slearn-router), all made by `make_acl.py secrets` (docs/security.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
    spec:
      # Nothing here talks to the Kubernetes API: no token to steal.
      automountServiceAccountToken: false
      # The image's user (10001) reads the mounted secrets through their group.
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: router
          image: slearn
          args: ["router", "--config", "/etc/slearn/zenoh/acl/router-acl.json5"]
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          volumeMounts:
            - {name: tls, mountPath: /etc/slearn/tls, readOnly: true}
            - {name: auth, mountPath: /etc/slearn/auth, readOnly: true}
          readinessProbe:
            tcpSocket: {port: 7447}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: 7447}
            periodSeconds: 20
          resources:
            requests: {cpu: "250m", memory: "128Mi"}
            limits: {memory: "1Gi"}
          securityContext:
            runAsNonRoot: true
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
      volumes:
        - name: tls
          projected:
            defaultMode: 288  # 0440
            sources:
              - configMap: {name: slearn-ca, items: [{key: ca.pem, path: ca.pem}]}
              - secret: {name: slearn-router, items: [{key: router.pem, path: router.pem},
                                                      {key: router-key.pem, path: router-key.pem}]}
        - name: auth
          secret: {secretName: slearn-router, defaultMode: 288, items: [{key: users.txt, path: users.txt}]}
---
# Inside the cluster. To let processes on other machines join (more worlds, a planner,
# `slearn status`), make this a LoadBalancer or NodePort: they log in like the pods do,
# with their identity's config (docs/deploy.md), and the router's certificate must carry
# the name they connect to (make_acl.py secrets --router-names).
apiVersion: v1
kind: Service
metadata:
  name: router
  labels: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/name: slearn, app.kubernetes.io/component: router}
  ports:
    - name: zenoh
      port: 7447
      targetPort: 7447
      protocol: TCP
