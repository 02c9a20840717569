n=$(ls /tmp/devw/part? 2>/dev/null | wc -l); [ "$n" -eq 6 ] || { ls /tmp/devw; echo "have $n of 6 parts"; exit 3; }
mkdir -p /tmp/devw/whl && cat /tmp/devw/part? | tar x -C /tmp/devw/whl && python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/devw/whl/*.whl && echo installed
rm -rf /tmp/code && mkdir -p /tmp/code && cp -r yoeo_policies evaluation datasets pyproject.toml .carry/dev /tmp/code/
