# Fine-tuning: the lower bound. No distillation, no memory: the empty composition of parts.
name: finetune
parts: []
