# A two-hand grasp candidate with its optimizer energy and ranking score.
std_msgs/Header header
HandGrasp first_hand
HandGrasp second_hand
float64 energy                             # optimizer energy (lower is better)
float64 score                              # ranking score (higher is better)
string method                              # e.g. "ours", "bimangrasp"
