# Quick start: `make fly` and `make test` on a fresh machine. Each target creates .venv when missing
# and installs the CPU build of torch (this machine's disk has torch==2.13.0) before the project, so
# pip never pulls a multi-GB CUDA build.
VENV  ?= .venv
PY    := $(VENV)/bin/python
BIN   := $(VENV)/bin
STAMP := $(VENV)/.skydodge-installed
TORCH ?= torch==2.13.0

.PHONY: setup fly test test-all bench lint clean

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[all,dev]"
	@touch $(STAMP)

setup: $(STAMP)

fly: setup
	$(BIN)/skydodge fly --policy ddmp --layouts 3 --seconds 30

test: setup
	$(BIN)/pytest -q

bench: setup
	$(BIN)/skydodge bench env --json
	$(BIN)/skydodge bench sitl --json

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# Retrain every shipped model from scratch (about 10 h on 2 CPU cores), export, score, write cards.
.PHONY: train-teacher train-vision zoo-eval cards
train-teacher: setup
	$(BIN)/skydodge train teacher --out runs/teacher --seed 0
	$(BIN)/skydodge train teacher --phase 3 --init runs/teacher/phase3.zip --set 'gamma=[0.99,0.99,0.95]' --steps 6000000 --out runs/teacher_fast95
	cp runs/teacher_fast95/teacher.pt policies/zoo/teacher.pt && cp runs/teacher_fast95/summary.json policies/zoo/teacher_speed_summary.json
	$(BIN)/skydodge export --policy teacher --out policies/zoo

VISION_DATA = $(foreach r,0 1 2 3 4 5 6 7,--data runs/vision/policy_round$(r).npz)
# The vision models imitate the curriculum teacher (before its speed fine-tune); the DDM ships its head.
VISION_TEACHER = runs/teacher/teacher.pt
DAGGER_DATA = $(VISION_DATA) $(foreach r,1 2 3,--data runs/dagger/policy_$(r).npz) --data runs/dagger_lr25e-5_try/policy_2.npz
DDM_SOUP = runs/vision/ddm_ft3.pt runs/dagger_big/ddm_1.pt runs/vision/ddm_ft4.pt
ALL_DATA = $(DAGGER_DATA) --data runs/dagger_big/policy_1.npz
FLOWN_DATA = $(foreach d,dagger_soup dagger_soup2 student3 student4,--data runs/$(d)/policy_1.npz)
# The ranked detector's recipe (detector.md) and the data of the chain distilled onto it: each step as both detectors see it
RANKED = --set classes=ranked --set context=true --set fpn=true --set labels=visible --set iou_objectness=true --set mirror=true --set shift_px=12 --set ema=0.999
CHAIN2_DATA = --data runs/chain2/ranked_clip_1.npz --data runs/chain2/dagger_xc/policy_1.npz --source-data runs/chain/ddmp_flown/policy_1.npz --source-data runs/chain2/dagger_xc/policy_1.old.npz
train-vision: setup
	$(BIN)/skydodge train vision --out runs/vision --teacher $(VISION_TEACHER)
	for m in detector ddm student-tcn student-transformer; do cp runs/vision/$$m.pt policies/zoo/$$m.pt; done
	$(BIN)/skydodge train ddm --teacher $(VISION_TEACHER) --init runs/vision/ddm_round7.pt $(VISION_DATA) --epochs 3 --set lr=5e-4 --out runs/vision/ddm_ft.pt
	$(BIN)/skydodge train ddm --teacher $(VISION_TEACHER) --init runs/vision/ddm_ft.pt $(VISION_DATA) --epochs 9 --set lr=5e-4 --out runs/vision/ddm_ft2.pt
	# More DAgger data flown by ddm_ft2: 3 gentle rounds; a branch at lr 2.5e-4 (its round-2 data kept); one 300k-step round
	$(BIN)/skydodge train dagger --ddm runs/vision/ddm_ft2.pt --teacher $(VISION_TEACHER) $(VISION_DATA) --set rounds=3 --out runs/dagger
	$(BIN)/skydodge train dagger --ddm runs/vision/ddm_ft2.pt --teacher $(VISION_TEACHER) $(VISION_DATA) --set rounds=2 --set lr=2.5e-4 --set epochs=3 --out runs/dagger_lr25e-5_try
	$(BIN)/skydodge train dagger --ddm runs/vision/ddm_ft2.pt --teacher $(VISION_TEACHER) $(DAGGER_DATA) --set rounds=1 --set steps=300000 --set epochs=6 --set lr=2.5e-4 --set seed=300 --out runs/dagger_big
	$(BIN)/skydodge train ddm --teacher $(VISION_TEACHER) --init runs/vision/ddm_ft2.pt $(VISION_DATA) $(foreach r,1 2 3,--data runs/dagger/policy_$(r).npz) --epochs 3 --set lr=1.25e-4 --set action_weight=3 --out runs/vision/ddm_ft3.pt
	$(BIN)/skydodge train ddm --teacher $(VISION_TEACHER) --init runs/vision/ddm_ft2.pt $(DAGGER_DATA) --data runs/dagger_big/policy_1.npz --epochs 3 --set lr=1.25e-4 --set action_weight=3 --set seed=1 --out runs/vision/ddm_ft4.pt
	# The first DDM soup: the weight average of three fine-tunes of ddm_ft2 (a uniform model soup) ...
	$(BIN)/skydodge train soup $(DDM_SOUP) --out runs/vision/ddm_soup.pt
	# ... which flies one more DAgger round; the second soup averages it with its fine-tune on that round
	$(BIN)/skydodge train dagger --ddm runs/vision/ddm_soup.pt --teacher $(VISION_TEACHER) --set rounds=1 --set steps=300000 --set epochs=3 --set lr=1.25e-4 --set seed=600 --out runs/dagger_soup
	$(BIN)/skydodge train soup runs/vision/ddm_soup.pt runs/dagger_soup/ddm_1.pt --out runs/vision2/ddm_soup2.pt
	# The student Transformer: the first soup's encoder, 3 epochs on all 710,000 steps, then a DAgger round it flies ...
	$(BIN)/skydodge train student --arch transformer --init-encoder runs/vision/ddm_soup.pt $(ALL_DATA) --epochs 3 --set lr=1.25e-4 --out runs/student2/st_enc.pt
	$(BIN)/skydodge train dagger --student runs/student2/st_enc.pt --teacher $(VISION_TEACHER) $(ALL_DATA) --set rounds=1 --set steps=100000 --set epochs=3 --set lr=1.25e-4 --set seed=500 --out runs/student2/dagger
	# ... and the shipped one a second round it flies, fine-tuned on it and the 300,000 steps the first soup flew
	$(BIN)/skydodge train dagger --student runs/student2/dagger/ddm_1.pt --teacher $(VISION_TEACHER) --data runs/dagger_soup/policy_1.npz --set rounds=1 --set steps=150000 --set epochs=3 --set lr=1.25e-4 --set seed=800 --out runs/student3
	cp runs/student3/ddm_1.pt policies/zoo/student-transformer.pt && cp runs/student3/ddm_1.json policies/zoo/student-transformer.report.json
	# The shipped DDM: the third ingredient trains on the rounds flown by the first soup, the second soup and the student
	$(BIN)/skydodge train dagger --ddm runs/vision2/ddm_soup2.pt --teacher $(VISION_TEACHER) --data runs/dagger_soup/policy_1.npz --set rounds=1 --set steps=150000 --set epochs=3 --set lr=1.25e-4 --set seed=700 --out runs/dagger_soup2
	$(BIN)/skydodge train ddm --teacher $(VISION_TEACHER) --init runs/vision/ddm_soup.pt --data runs/dagger_soup/policy_1.npz --data runs/dagger_soup2/policy_1.npz --data runs/student3/policy_1.npz --epochs 3 --set lr=1.25e-4 --out runs/vision3/ddm_c.pt
	$(BIN)/skydodge train soup runs/vision/ddm_soup.pt runs/dagger_soup/ddm_1.pt runs/vision3/ddm_c.pt --out runs/vision3/soup_1c.pt
	# The student TCN: the steps flown by the DDM soups and the student Transformer (a third student round
	# for its data), 3 epochs at lr 1e-3, then four DAgger rounds of its own (teacher's action flown 50 %, 25 %, 0 %, 0 %)
	$(BIN)/skydodge train dagger --student runs/student3/ddm_1.pt --teacher $(VISION_TEACHER) --data runs/dagger_soup2/policy_1.npz --set rounds=1 --set steps=150000 --set epochs=3 --set lr=1.25e-4 --set seed=900 --out runs/student4
	$(BIN)/skydodge train student --arch tcn $(FLOWN_DATA) --epochs 3 --set lr=1e-3 --set readout=last+mean --out runs/tcn2/student-tcn.pt
	$(BIN)/skydodge train dagger --student runs/tcn2/student-tcn.pt --teacher $(VISION_TEACHER) $(FLOWN_DATA) --set rounds=1 --set steps=100000 --set beta=0.5 --set epochs=3 --set lr=2.5e-4 --set seed=1100 --out runs/tcn3
	$(BIN)/skydodge train dagger --student runs/tcn3/ddm_1.pt --teacher $(VISION_TEACHER) $(FLOWN_DATA) --data runs/tcn3/policy_1.npz --set rounds=1 --set steps=100000 --set beta=0.25 --set epochs=3 --set lr=2.5e-4 --set seed=1200 --out runs/tcn4
	$(BIN)/skydodge train dagger --student runs/tcn4/ddm_1.pt --teacher $(VISION_TEACHER) $(FLOWN_DATA) --data runs/tcn3/policy_1.npz --data runs/tcn4/policy_1.npz --set rounds=1 --set steps=100000 --set beta=0.0 --set epochs=3 --set lr=2.5e-4 --set seed=1300 --out runs/tcn5
	$(BIN)/skydodge train dagger --student runs/tcn5/ddm_1.pt --teacher $(VISION_TEACHER) $(FLOWN_DATA) $(foreach r,3 4 5,--data runs/tcn$(r)/policy_1.npz) --set rounds=1 --set steps=100000 --set beta=0.0 --set epochs=3 --set lr=2.5e-4 --set seed=1400 --out runs/tcn6
	cp runs/tcn6/ddm_1.pt policies/zoo/student-tcn.pt && cp runs/tcn6/ddm_1.json policies/zoo/student-tcn.report.json
	# The shipped DDM: a 4-layer distillate of the third soup (a 3-layer one from scratch flies a DAgger round for its data)
	$(BIN)/skydodge train ddm --distill-from runs/vision3/soup_1c.pt $(FLOWN_DATA) --epochs 6 --set layers=3 --set lr=5e-4 --set action_weight=3 --out runs/distill/ddm_l3.pt
	$(BIN)/skydodge train dagger --ddm runs/distill/ddm_l3.pt --teacher $(VISION_TEACHER) $(FLOWN_DATA) --set rounds=1 --set steps=150000 --set epochs=3 --set lr=2.5e-4 --set action_weight=3 --set distill_from=runs/vision3/soup_1c.pt --set seed=900 --out runs/distill/dagger_l3
	$(BIN)/skydodge train ddm --distill-from runs/vision3/soup_1c.pt $(FLOWN_DATA) --data runs/distill/dagger_l3/policy_1.npz --epochs 6 --set layers=4 --set distill_init=blocks --set lr=3e-4 --set action_weight=3 --out runs/distill/ddm_l4b.pt
	cp runs/distill/ddm_l4b.pt policies/zoo/ddm.pt && cp runs/distill/ddm_l4b.json policies/zoo/ddm.report.json && cp runs/vision3/soup_1c.json policies/zoo/ddm-soup.report.json
	cp runs/vision/vision_report.json policies/zoo/vision_report.json
	# The onboard detector: a narrower one distilled to make the trained detector's embedding
	cp policies/zoo/detector.pt policies/zoo/detector-source.pt && cp runs/vision/detector.json policies/zoo/detector-source.report.json
	$(BIN)/skydodge dataset detector --frames 16000 --seed 0 --out runs/vision/detector_frames16k
	$(BIN)/skydodge train detector --data runs/vision/detector_frames16k --distill-from policies/zoo/detector-source.pt --out runs/vision/detector_small.pt
	cp runs/vision/detector_small.pt policies/zoo/detector.pt && cp runs/vision/detector_small.json policies/zoo/detector.report.json
	# That chain is v1: kept in policies/zoo/v1 as the source of the shipped one, distilled onto the ranked detector
	mkdir -p policies/zoo/v1 && for m in detector ddm student-tcn student-transformer; do cp policies/zoo/$$m.pt policies/zoo/v1/$$m.pt; done
	$(BIN)/skydodge train detector --data runs/vision/detector_frames16k --epochs 60 $(RANKED) --out runs/shift60/detector.pt
	$(BIN)/skydodge train detector --data runs/vision/detector_frames16k --epochs 20 $(RANKED) --set lr=5e-4 --set clip_boxes=true --init runs/shift60/detector.pt --out runs/clip_tune/detector.pt
	cp runs/clip_tune/detector.pt policies/zoo/detector.pt && cp runs/clip_tune/detector.json policies/zoo/detector.report.json
	$(BIN)/skydodge train dagger --ddm policies/zoo/v1/ddm.pt --detector policies/zoo/v1/detector.pt --set rounds=1 --set steps=300000 --set epochs=0 --set store_frames=true --set seed=5000 --out runs/chain/ddmp_flown
	$(BIN)/skydodge dataset reembed --data runs/chain/ddmp_flown/policy_1.npz --detector policies/zoo/detector.pt --out runs/chain2/ranked_clip_1.npz
	$(BIN)/skydodge train ddm --distill-from policies/zoo/v1/ddm.pt --source-data runs/chain/ddmp_flown/policy_1.npz --data runs/chain2/ranked_clip_1.npz --init-encoder policies/zoo/v1/ddm.pt --set layers=4 --epochs 6 --set lr=3e-4 --set action_weight=3 --out runs/chain2/ddm_xc.pt
	$(BIN)/skydodge train dagger --ddm runs/chain2/ddm_xc.pt --detector policies/zoo/detector.pt --set rounds=1 --set steps=150000 --set epochs=0 --set store_frames=true --set seed=5200 --out runs/chain2/dagger_xc
	$(BIN)/skydodge dataset reembed --data runs/chain2/dagger_xc/policy_1.npz --detector policies/zoo/v1/detector.pt --out runs/chain2/dagger_xc/policy_1.old.npz
	$(BIN)/skydodge train ddm --distill-from policies/zoo/v1/ddm.pt $(CHAIN2_DATA) --init runs/chain2/ddm_xc.pt --epochs 4 --set lr=1.5e-4 --set action_weight=3 --out runs/chain2/ddm_xc2.pt
	cp runs/chain2/ddm_xc2.pt policies/zoo/ddm.pt && cp runs/chain2/ddm_xc2.json policies/zoo/ddm.report.json
	$(BIN)/skydodge train student --arch transformer --distill-from policies/zoo/v1/student-transformer.pt $(CHAIN2_DATA) --init policies/zoo/v1/student-transformer.pt --epochs 4 --set lr=3e-4 --out runs/chain2/st_xc.pt
	cp runs/chain2/st_xc.pt policies/zoo/student-transformer.pt && cp runs/chain2/st_xc.json policies/zoo/student-transformer.report.json
	$(BIN)/skydodge train student --arch tcn --distill-from policies/zoo/v1/student-tcn.pt $(CHAIN2_DATA) --init policies/zoo/v1/student-tcn.pt --epochs 4 --set lr=3e-4 --out runs/chain2/tcn_xc.pt
	# ... which flies one DAgger round (the teacher's action on half the steps) for its data, read by both detectors
	$(BIN)/skydodge train dagger --student runs/chain2/tcn_xc.pt --detector policies/zoo/detector.pt --set rounds=1 --set steps=60000 --set beta=0.5 --set epochs=1 --set store_frames=true --set seed=5300 --out runs/chain2/dagger_tcn
	$(BIN)/skydodge dataset reembed --data runs/chain2/dagger_tcn/policy_1.npz --detector policies/zoo/v1/detector.pt --out runs/chain2/dagger_tcn/policy_1.old.npz
	$(BIN)/skydodge train student --arch tcn --distill-from policies/zoo/v1/student-tcn.pt $(CHAIN2_DATA) --data runs/chain2/dagger_tcn/policy_1.npz --source-data runs/chain2/dagger_tcn/policy_1.old.npz --init runs/chain2/tcn_xc.pt --epochs 4 --set lr=3e-4 --out runs/chain2/tcn_xd.pt
	cp runs/chain2/tcn_xd.pt policies/zoo/student-tcn.pt && cp runs/chain2/tcn_xd.json policies/zoo/student-tcn.report.json
	for p in detector ddmp student-tcn student-transformer; do $(BIN)/skydodge export --policy $$p --out policies/zoo; done

zoo-eval: setup
	for p in teacher ddmp student-transformer student-tcn; do r=$$( [ $$p = teacher ] && echo torch || echo onnx ); \
	  $(BIN)/skydodge eval --policy $$p --runtime $$r --projectiles --json > policies/zoo/$$p.eval.projectiles.json && \
	  $(BIN)/skydodge eval --policy $$p --runtime $$r --no-projectiles --json > policies/zoo/$$p.eval.no_projectiles.json; \
	done
	for p in ddmp student-transformer; do \
	  $(BIN)/skydodge eval --policy $$p --runtime onnx-int8 --projectiles --json > policies/zoo/$$p.int8.eval.projectiles.json && \
	  $(BIN)/skydodge eval --policy $$p --runtime onnx-int8 --no-projectiles --json > policies/zoo/$$p.int8.eval.no_projectiles.json; \
	done

cards: setup
	$(BIN)/python -m tools.cards policies/zoo
