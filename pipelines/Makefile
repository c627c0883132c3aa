# pushbox pipelines: simulate -> extract -> train -> evaluate -> report with real file targets.
#
#   make -f pipelines/Makefile PROFILE=quick            # the main job (two rounds); ends with the report's path
#   make -f pipelines/Makefile PROFILE=quick ablation   # the paper's model grid (Tables II and III)
#   make -j2 -f pipelines/Makefile PROFILE=quick JOBS=--jobs=1 ablation   # the same, two trainings at a time
#   make -f pipelines/Makefile PROFILE=quick study      # N_ObjB against the budget, with and without probes
#   make -f pipelines/Makefile PROFILE=quick-rounds     # the quick profile with a third round of collection
#   make -f pipelines/Makefile PROFILE=tiny RUN=/tmp/x  # outputs under another directory
#   make -f pipelines/Makefile PROFILE=paper FEATURES=cuda DEVICE=cuda   # train and evaluate on a GPU
#
# Run from the repository root. Each stage depends on a stamp holding the sha256 of the config
# sections it reads, rewritten only when that hash changes: touching the config reruns nothing,
# changing [train] reruns training, evaluation and the report but not simulation or extraction.
# A stage writes its files under temporary names and renames them when complete, so a killed
# stage leaves no target that looks up to date; .DELETE_ON_ERROR removes a target whose recipe
# failed.

PROFILE ?= quick
CONFIG  ?= pipelines/$(PROFILE).toml
RUN     ?= runs/$(PROFILE)
BIN     ?= target/release/pushbox
# Extra flags for every stage, e.g. JOBS=--jobs=2.
JOBS    ?=
# Where networks train and run (cpu, cuda, cuda:N, wgpu) and the cargo features the binary needs
# for it (cuda, wgpu). The device is not part of a target's identity: switching it reruns nothing.
DEVICE   ?= cpu
FEATURES ?=

STAMPS := $(RUN)/stamps
MODEL  ?= mhead-visenc
BASELINES := random edge toward-box greedy-oracle
# The ablation grid's epochs per model (empty: the profile's train.epochs). On the quick profile
# ten of the main job's thirty epochs run all seventeen models, their evaluations and the one
# report in about an hour on 2 cores (make -j2 JOBS=--jobs=1; see README); five epochs left most
# models untrained. ABLATION_EPOCHS= on the command line gives every model the profile's budget.
# The grid lives in $(RUN)/ablation/, apart from the main job's model.
ABLATION_EPOCHS_quick := 10
ABLATION_EPOCHS ?= $(ABLATION_EPOCHS_$(PROFILE))
ABLATION_DIR := $(RUN)/ablation

.DELETE_ON_ERROR:
.SUFFIXES:
.PHONY: all ablation budget study clean-run
.SECONDARY:

all: $(RUN)/report/index.html
	@echo "report: $(RUN)/report/index.html"

# --- the binary ------------------------------------------------------------------------------
SOURCES := Cargo.toml Cargo.lock build.rs $(wildcard schemas/*.proto) $(shell find src assets -type f 2>/dev/null)
# FEATURES is part of the binary's identity: its stamp beside the binary is rewritten only when
# it changes (a new stamp for the default build is dated 1970, so it forces no rebuild).
FEATURES_STAMP := $(BIN).features
$(shell mkdir -p $(dir $(BIN)); \
  if [ ! -f $(FEATURES_STAMP) ]; then echo '$(FEATURES)' > $(FEATURES_STAMP); [ -n '$(FEATURES)' ] || touch -d @0 $(FEATURES_STAMP); \
  elif [ "$$(cat $(FEATURES_STAMP))" != '$(FEATURES)' ]; then echo '$(FEATURES)' > $(FEATURES_STAMP); fi)
# $(call stamp_value,FILE,VALUE): FILE holds VALUE, rewritten (and so newer) only when VALUE
# changes; for settings that are not in the config but decide a target.
stamp_value = $(shell mkdir -p $(dir $(1)); [ -f $(1) ] && [ "$$(cat $(1))" = '$(2)' ] || echo '$(2)' > $(1))
# The grid's budget is not in the config, so a stamp holds it.
ABLATION_BUDGET_STAMP := $(STAMPS)/ablation-epochs
$(call stamp_value,$(ABLATION_BUDGET_STAMP),$(ABLATION_EPOCHS))
$(BIN): $(SOURCES) $(FEATURES_STAMP)
	cargo build --release --locked $(if $(FEATURES),--features $(FEATURES))
	@touch $@

# --- config stamps: <name>.sha changes only when the hash of its sections changes -------------
SECTIONS_simulate := world simulation
SECTIONS_extract  := world rewards
SECTIONS_train    := world train
SECTIONS_evaluate := world simulation rewards evaluate

# <name>.checked takes the mtime of <name>.sha, so once nothing changed both are up to date
# (also for `make -q`); after a mere touch of the config only this cheap check reruns.
$(STAMPS)/%.checked: $(CONFIG) | $(BIN)
	@mkdir -p $(STAMPS)
	@$(BIN) config-hash --config $(CONFIG) $(SECTIONS_$*) > $(STAMPS)/$*.sha.new
	@if cmp -s $(STAMPS)/$*.sha.new $(STAMPS)/$*.sha; then rm $(STAMPS)/$*.sha.new; \
	 else mv $(STAMPS)/$*.sha.new $(STAMPS)/$*.sha; echo "config [$(SECTIONS_$*)] for $* changed"; fi
	@touch -r $(STAMPS)/$*.sha $@

$(STAMPS)/%.sha: $(STAMPS)/%.checked ;

# --- stages ----------------------------------------------------------------------------------
# $(call TIMED,NAME,COMMAND): runs COMMAND and writes its wall-clock seconds to
# $(RUN)/timing/NAME.seconds, which the report's budget study adds to the training time.
TIMED = start=$$(date +%s.%N) && $(2) && mkdir -p $(RUN)/timing && \
  awk -v a=$$start -v b=$$(date +%s.%N) 'BEGIN { printf "%.1f\n", b - a }' > $(RUN)/timing/$(1).seconds

$(RUN)/episodes/simulate.json: $(STAMPS)/simulate.sha
	$(call TIMED,simulate,$(BIN) simulate --config $(CONFIG) --out $(RUN)/episodes --force $(JOBS))

$(RUN)/experiences.parquet $(RUN)/episodes.parquet $(RUN)/dataset.json &: $(RUN)/episodes/simulate.json $(STAMPS)/extract.sha
	$(call TIMED,extract,$(BIN) extract --episodes $(RUN)/episodes --out $(RUN) --config $(CONFIG) --force $(JOBS))

# Model names and their flags: Table II (variant x encoding) and Table III (kernel, losses). The
# Table II models use the profile's own kernel sigma (quick: 10, tiny and paper: 5), so the grid
# lists the other sigmas of Table III.
FLAGS_shead-botenc      := --model shead --encoding botenc
FLAGS_shead-visenc      := --model shead --encoding visenc
FLAGS_tnets-botenc      := --model tnets --encoding botenc
FLAGS_tnets-visenc      := --model tnets --encoding visenc
FLAGS_mhead-botenc      := --model mhead --encoding botenc
FLAGS_mhead-visenc      := --model mhead --encoding visenc
FLAGS_mhead-combined    := --model mhead --encoding combined
FLAGS_mhead-botenc-sigma-none := --model mhead --encoding botenc --kernel-sigma none
FLAGS_mhead-visenc-sigma-none := --model mhead --encoding visenc --kernel-sigma none
FLAGS_mhead-botenc-sigma-5    := --model mhead --encoding botenc --kernel-sigma 5
FLAGS_mhead-visenc-sigma-5    := --model mhead --encoding visenc --kernel-sigma 5
FLAGS_mhead-botenc-sigma-20   := --model mhead --encoding botenc --kernel-sigma 20
FLAGS_mhead-visenc-sigma-20   := --model mhead --encoding visenc --kernel-sigma 20
FLAGS_mhead-botenc-losses-qm  := --model mhead --encoding botenc --losses qm
FLAGS_mhead-visenc-losses-qm  := --model mhead --encoding visenc --losses qm
FLAGS_mhead-botenc-losses-q-m := --model mhead --encoding botenc --losses q,m
FLAGS_mhead-visenc-losses-q-m := --model mhead --encoding visenc --losses q,m
ABLATION := shead-botenc shead-visenc tnets-botenc tnets-visenc mhead-botenc mhead-visenc mhead-combined \
            mhead-botenc-sigma-none mhead-visenc-sigma-none mhead-botenc-sigma-5 mhead-visenc-sigma-5 \
            mhead-botenc-sigma-20 mhead-visenc-sigma-20 mhead-botenc-losses-qm mhead-visenc-losses-qm \
            mhead-botenc-losses-q-m mhead-visenc-losses-q-m

# An interrupted training (its checkpoint is there, its card is not) continues from its last
# finished epoch, bit for bit, when its data and settings are unchanged (train refuses the
# checkpoint otherwise, and the run starts over): a long grid can be run in parts.
# $(call TRAIN,DIR,FLAGS): train the model named by the target's stem into DIR/models/.
TRAIN = $(BIN) train --config $(CONFIG) --data $(RUN)/experiences.parquet --out $(1)/models/$* $(FLAGS_$*) $(2) --device $(DEVICE) $(JOBS)
RESUME_OR_TRAIN = if [ -f $(1)/models/$*/checkpoint/state.json ] && $(call TRAIN,$(1),$(2)) --resume; then :; \
  else $(call TRAIN,$(1),$(2)) --force; fi
EVALUATE_MODEL = $(BIN) evaluate --config $(CONFIG) --model $(1)/models/$* --out $(1)/eval/$* --force --device $(DEVICE) $(JOBS)

$(RUN)/models/%/config.json: $(RUN)/experiences.parquet $(STAMPS)/train.sha
	$(call RESUME_OR_TRAIN,$(RUN),)

$(RUN)/eval/%/summary.json: $(RUN)/models/%/config.json $(STAMPS)/evaluate.sha
	$(call EVALUATE_MODEL,$(RUN))

$(ABLATION_DIR)/models/%/config.json: $(RUN)/experiences.parquet $(STAMPS)/train.sha $(ABLATION_BUDGET_STAMP)
	$(call RESUME_OR_TRAIN,$(ABLATION_DIR),$(if $(ABLATION_EPOCHS),--epochs $(ABLATION_EPOCHS)))

$(ABLATION_DIR)/eval/%/summary.json: $(ABLATION_DIR)/models/%/config.json $(STAMPS)/evaluate.sha
	$(call EVALUATE_MODEL,$(ABLATION_DIR))

# Baselines run on the same scenarios (same evaluate.seed) and need no model.
$(RUN)/baselines/%/summary.json: $(STAMPS)/evaluate.sha
	$(BIN) evaluate --config $(CONFIG) --policy $* --out $(RUN)/baselines/$* --force $(JOBS)

# --- iterated collection (docs/results.md, "Iterated collection") ---------------------------
# With ROUNDS > 1 the main job collects in rounds. Round 1 is the collection above and its model
# $(RUN)/models/$(MODEL). Each later round r simulates simulation.episodes new scenarios
# (`simulate --round r`) driven by round r-1's model (simulation.model_push_fraction of the
# pushes, the rest from the exploration mix) into $(RUN)/round<r>/episodes, extracts every round
# so far into $(RUN)/round<r>/, and trains $(RUN)/models/$(MODEL).round<r> from round r-1's
# weights (`train --init`) with ROUND_TRAIN_FLAGS. The report shows every round's model; the last
# is the main job's result. The ablation grid and the budget study train on round 1's data.
# quick: two rounds, the main job; quick-rounds: the same with a third round (docs/results.md).
# ROUNDS=1 stops the quick profile after its first round.
ROUNDS_quick := 2
ROUNDS_quick-rounds := 3
ROUNDS ?= $(or $(ROUNDS_$(PROFILE)),1)
ROUND_TRAIN_FLAGS_quick := --epochs 15 --learning-rate 0.001
ROUND_TRAIN_FLAGS_quick-rounds := $(ROUND_TRAIN_FLAGS_quick)
ROUND_TRAIN_FLAGS ?= $(ROUND_TRAIN_FLAGS_$(PROFILE))
# The flags are not in the config, so a stamp holds them.
ROUND_FLAGS_STAMP := $(STAMPS)/round-train-flags
$(call stamp_value,$(ROUND_FLAGS_STAMP),$(ROUND_TRAIN_FLAGS))
ROUND_NUMBERS := 1 2 3 4 5 6 7 8 9
LATER_ROUNDS := $(wordlist 2,$(ROUNDS),$(ROUND_NUMBERS))
previous_round = $(word $(1),0 $(ROUND_NUMBERS))
round_model = $(RUN)/models/$(MODEL)$(if $(filter 1,$(1)),,.round$(1))
round_episodes = $(if $(filter 1,$(1)),$(RUN)/episodes,$(RUN)/round$(1)/episodes)
rounds_up_to = $(wordlist 1,$(1),$(ROUND_NUMBERS))

# $(call ROUND_RULES,r): the collection, dataset and model of round r.
define ROUND_RULES
$(RUN)/round$(1)/episodes/simulate.json: $(call round_model,$(call previous_round,$(1)))/config.json $(STAMPS)/simulate.sha
	$$(call TIMED,simulate-round$(1),$(BIN) simulate --config $(CONFIG) --out $(RUN)/round$(1)/episodes --round $(1) \
	  --model $(call round_model,$(call previous_round,$(1))) --force $(JOBS))

$(RUN)/round$(1)/experiences.parquet $(RUN)/round$(1)/episodes.parquet $(RUN)/round$(1)/dataset.json &: \
    $(foreach k,$(call rounds_up_to,$(1)),$(call round_episodes,$(k))/simulate.json) $(STAMPS)/extract.sha
	$$(call TIMED,extract-round$(1),$(BIN) extract $(foreach k,$(call rounds_up_to,$(1)),--episodes $(call round_episodes,$(k))) \
	  --out $(RUN)/round$(1) --config $(CONFIG) --force $(JOBS))

$(call round_model,$(1))/config.json: $(RUN)/round$(1)/experiences.parquet $(STAMPS)/train.sha $(ROUND_FLAGS_STAMP) \
    $(call round_model,$(call previous_round,$(1)))/config.json
	ROUND_TRAIN="$(BIN) train --config $(CONFIG) --data $(RUN)/round$(1)/experiences.parquet --out $(call round_model,$(1)) \
	  $(FLAGS_$(MODEL)) --init $(call round_model,$(call previous_round,$(1))) $(ROUND_TRAIN_FLAGS) --device $(DEVICE) $(JOBS)"; \
	if [ -f $(call round_model,$(1))/checkpoint/state.json ] && $$$$ROUND_TRAIN --resume; then :; else $$$$ROUND_TRAIN --force; fi
endef
$(foreach r,$(LATER_ROUNDS),$(eval $(call ROUND_RULES,$(r))))

ROUND_EVALS := $(foreach r,$(LATER_ROUNDS),$(RUN)/eval/$(MODEL).round$(r)/summary.json)
MAIN_EVALS := $(RUN)/eval/$(MODEL)/summary.json $(ROUND_EVALS) $(BASELINES:%=$(RUN)/baselines/%/summary.json)
# .SECONDARY makes every target intermediate, and make does not build a missing intermediate
# file for a target that is newer than the rest of its inputs: so a report made with ROUNDS=3
# would hide round 4 from ROUNDS=4. A stamp holding the list of the report's inputs, rewritten
# only when the list changes, makes the report out of date whenever an input is added.
REPORT_INPUTS_STAMP := $(STAMPS)/report-inputs
$(call stamp_value,$(REPORT_INPUTS_STAMP),$(MAIN_EVALS))
$(RUN)/report/index.html: $(MAIN_EVALS) $(REPORT_INPUTS_STAMP) $(BIN)
	$(BIN) report --out $(RUN)/report --force $(dir $(MAIN_EVALS))

ABLATION_EVALS := $(ABLATION:%=$(ABLATION_DIR)/eval/%/summary.json) $(BASELINES:%=$(RUN)/baselines/%/summary.json)
$(RUN)/ablation-report/index.html: $(ABLATION_EVALS) $(BIN)
	$(BIN) report --out $(RUN)/ablation-report --force $(dir $(ABLATION_EVALS))

ablation: $(RUN)/ablation-report/index.html
	@echo "report: $(RUN)/ablation-report/index.html"

# --- the budget study (docs/results.md, "Budget study") ------------------------------------
# `budget`: the profile's model (MODEL) trained at each of STUDY_EPOCHS (cosine over each run)
# and each of STUDY_SEEDS on the profile's data, each evaluated on the profile's scenarios.
# `study`: `budget` for every arm of STUDY_PROFILES (the same world and scenarios, other
# collection settings: no probes, probes by the exploration mix, probes aimed at objects), then
# one report over all of them with the baselines; its budget section plots N_ObjB against
# training samples and against wall-clock seconds, collection included.
STUDY_EPOCHS ?= 15 30
STUDY_SEEDS  ?= 1 2
STUDY_PROFILES_quick := quick-no-probes quick quick-objects
STUDY_PROFILES ?= $(STUDY_PROFILES_$(PROFILE))
STUDY_DIR  := $(RUN)/study
# Runs are named PROFILE.eEPOCHS.sSEED, so that a report over every arm tells them apart.
STUDY_RUNS = $(foreach e,$(STUDY_EPOCHS),$(foreach s,$(STUDY_SEEDS),$(1).e$(e).s$(s)))
# quick.e15.s2 -> --epochs 15 --seed 2
study_flags = --epochs $(patsubst e%,%,$(word 2,$(subst ., ,$(1)))) --seed $(patsubst s%,%,$(word 3,$(subst ., ,$(1))))

$(STUDY_DIR)/models/%/config.json: $(RUN)/experiences.parquet $(STAMPS)/train.sha
	$(call RESUME_OR_TRAIN,$(STUDY_DIR),$(FLAGS_$(MODEL)) $(call study_flags,$*))

$(STUDY_DIR)/eval/%/summary.json: $(STUDY_DIR)/models/%/config.json $(STAMPS)/evaluate.sha
	$(call EVALUATE_MODEL,$(STUDY_DIR))

budget: $(foreach r,$(call STUDY_RUNS,$(PROFILE)),$(STUDY_DIR)/eval/$(r)/summary.json)

STUDY_REPORT := runs/$(PROFILE)-study/report
study: $(MAIN_EVALS)
	@[ -n "$(STUDY_PROFILES)" ] || { echo "no STUDY_PROFILES for profile $(PROFILE)"; exit 1; }
	for arm in $(STUDY_PROFILES); do \
	  $(MAKE) -f pipelines/Makefile PROFILE=$$arm BIN=$(BIN) JOBS=$(JOBS) DEVICE=$(DEVICE) STUDY_EPOCHS="$(STUDY_EPOCHS)" \
	    STUDY_SEEDS="$(STUDY_SEEDS)" budget || exit 1; done
	$(BIN) report --out $(STUDY_REPORT) --force \
	  $(foreach arm,$(STUDY_PROFILES),$(foreach r,$(call STUDY_RUNS,$(arm)),runs/$(arm)/study/eval/$(r))) \
	  $(BASELINES:%=$(RUN)/baselines/%)
	@echo "report: $(STUDY_REPORT)/index.html"

clean-run:
	rm -rf $(RUN)
