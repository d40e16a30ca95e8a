# kubectl apply -k deploy/k8s
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: onepose
resources:
  - namespace.yaml
  - serviceaccount.yaml
  - configmap.yaml
  - secret.yaml          # PLACEHOLDERS: replace, or drop this line and create the Secret out of band
  - redis.yaml           # development Redis; drop it when ONEPOSE_QUEUE points at a managed Redis
  - mapper.yaml
  - mapper-worker.yaml
  - localizer.yaml
  - localizer-hpa.yaml
  - localizer-pdb.yaml
# Point the manifests' image at your registry:
images:
  - name: onepose
    newName: onepose     # e.g. registry.example.com/onepose
    newTag: 0.1.0
