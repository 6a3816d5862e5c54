from avavla.model.ava import AVAModel, ReasoningContext, ReasoningResult, StepOut

__all__ = ["AVAModel", "ReasoningContext", "ReasoningResult", "StepOut"]
