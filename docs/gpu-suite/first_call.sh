# The call that starts the machine (carry .carry/s7: the gymnasium, farama-notifications and pytest wheels in .carry/s7/gym): no MuJoCo Warp needed
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .carry/s7/gym/*.whl 2>&1 | grep -v WARN
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; python -c "import torch, safetensors, tqdm; print(torch.__version__)"
python bench/profile_training_step.py --tf32 on --steps 10 --json $OUT/prof.json > $OUT/prof.txt 2>&1
grep -v Warn $OUT/prof.txt | tail -30; date +%T
timeout 150 python -m pytest -q -p no:cacheprovider tests/test_capture.py tests/test_bc.py tests/test_steps.py tests/test_algorithm.py tests/test_trainer.py tests/test_neighbours.py -k "cuda or capture" 2>&1 | tail -8 | tee $OUT/pytest_train.txt
date +%T
# (--autotune on did not finish compiling the three losses in 280 s on an H100, 2026-12-14: give it a call of its own)
