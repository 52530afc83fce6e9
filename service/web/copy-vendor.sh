#!/bin/sh
# Copy the files the page and /docs serve from npm's node_modules into the package:
#   sh service/web/copy-vendor.sh service/web/node_modules service/static/vendor
# (make setup and the Dockerfile both run it; service/routes/page.py lists what it needs)
set -eu
src=$1
dest=$2
rm -rf "$dest"
install -D -m 644 "$src/three/build/three.module.js" "$dest/three/three.module.js"
install -D -m 644 "$src/three/LICENSE" "$dest/three/LICENSE"
for f in loaders/GLTFLoader.js controls/OrbitControls.js utils/BufferGeometryUtils.js; do
  install -D -m 644 "$src/three/examples/jsm/$f" "$dest/three/addons/$f"
done
for f in swagger-ui-bundle.js swagger-ui.css LICENSE; do
  install -D -m 644 "$src/swagger-ui-dist/$f" "$dest/swagger-ui/$f"
done
touch "$dest/.copied"
